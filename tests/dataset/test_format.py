"""The HDF5 dataset: round trip, checks that catch damage, and crash safety."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.dataset.format import (
    CameraInfo,
    Dataset,
    DatasetBusy,
    DatasetError,
    DatasetMeta,
    DatasetWriter,
    Episode,
    check,
)

K = [[100.0, 0, 100], [0, 100.0, 100], [0, 0, 1]]
MOUNT = [[0.0, -1.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.03], [0.0, 0.0, 0.0, 1.0]]


def meta() -> DatasetMeta:
    return DatasetMeta(
        task="pick",
        frame_rate_hz=10.0,
        cameras={
            "static": CameraInfo(200, 200, K, np.eye(4).tolist()),
            "ego": CameraInfo(84, 84, K, None, MOUNT),
        },
        marked=("red block",),
        relevant=("red block", "light bulb"),
    )


def episode(t: int, seed: int, play: bool = False) -> Episode:
    rng = np.random.default_rng(seed)
    markers = rng.normal(size=(t, 6)).astype(np.float32)
    markers[::3] = np.nan  # not seen on every third frame
    # within the physical bounds: joints in rad, the gripper's width in m, rad/s, 0/1
    state = np.hstack([rng.uniform(-2.8, 2.8, (t, 7)), rng.uniform(0, 0.08, (t, 1))])
    actions = np.hstack([rng.uniform(-2, 2, (t, 7)), rng.integers(0, 2, (t, 1))])
    state, actions = state.astype(np.float32), actions.astype(np.float32)
    return Episode(
        state=state,
        static_image=rng.integers(0, 255, (t, 200, 200, 3), dtype=np.uint8),
        ego_image=rng.integers(0, 255, (t, 84, 84, 3), dtype=np.uint8),
        markers=markers,
        static_boxes=np.full((t, 2, 4), np.nan, np.float32),
        ego_boxes=rng.uniform(0, 84, (t, 2, 4)).astype(np.float32),
        static_mask=rng.integers(0, 2, (t, 200, 200), dtype=np.uint8),
        ego_mask=rng.integers(0, 2, (t, 84, 84), dtype=np.uint8),
        ego_pose=np.tile(np.eye(4, dtype=np.float32), (t, 1, 1)),
        actions=None if play else actions,
        attrs={
            "scenario": "{}",
            "prompts": ["pick up the red block"],
            "seen": True,
            "success": True,
        },
    )


def test_round_trip_keeps_every_array_and_nan(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    eps = [episode(5, 1), episode(7, 2)]
    for ep in eps:
        writer.add(ep)
    writer.add(episode(4, 3, play=True), play=True)
    writer.consolidate()
    assert not (tmp_path / "d.hdf5.parts").exists()
    with Dataset(out) as ds:
        assert ds.meta == meta()
        assert ds.names() == ["demo_0", "demo_1"] and ds.names(play=True) == ["play_0"]
        for (_, got), want in zip(ds.episodes(), eps, strict=True):
            for key in (*Episode.OBS_KEYS, "actions"):
                np.testing.assert_array_equal(getattr(got, key), getattr(want, key))
            assert got.attrs["seen"] is True or got.attrs["seen"] == 1
        assert ds.episode("play_0", play=True).actions is None
    with h5py.File(out) as f:  # robomimic layout
        assert f["data/demo_1/actions"].shape == (7, 8)
        assert f["data/demo_1/obs/static_image"].shape == (7, 200, 200, 3)
        assert f["data"].attrs["total"] == 12
    assert check(out) == []


def test_check_reports_wrong_shapes_dtypes_nans_and_lengths(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    writer.add(episode(5, 1))
    writer.add(episode(5, 2))
    writer.add(episode(5, 3))
    writer.consolidate()
    with h5py.File(out, "a") as f:
        del f["data/demo_0/obs/ego_image"]
        f["data/demo_0/obs/ego_image"] = np.zeros((5, 64, 64, 3), np.uint8)
        del f["data/demo_1/actions"]
        f["data/demo_1/actions"] = np.zeros((4, 8), np.float32)
        f["data/demo_2/obs/state"][2, 3] = np.nan
    problems = check(out)
    assert any("demo_0/obs/ego_image: shape (5, 64, 64, 3)" in p for p in problems), problems
    assert any("demo_1: lengths disagree" in p for p in problems), problems
    assert any("demo_2/obs/state: 1 NaN" in p for p in problems), problems
    assert not any("/obs/markers" in p for p in problems)  # NaN is allowed there
    assert all("\n" not in p for p in problems)


def test_check_reports_a_truncated_file(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    writer.add(episode(5, 1))
    writer.consolidate()
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    problems = check(out)
    assert len(problems) >= 1
    assert "d.hdf5" in problems[0]
    with pytest.raises(DatasetError):
        Dataset(out)


def test_civil_data_check_exits_nonzero_with_one_line_per_problem(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    writer = DatasetWriter(out, meta())
    writer.add(episode(5, 1))
    writer.consolidate()
    ok = subprocess.run(
        [sys.executable, "-m", "civil.dataset.cli", "check", str(out)],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stdout + ok.stderr
    with h5py.File(out, "a") as f:
        del f["data/demo_0/obs/markers"]
    bad = subprocess.run(
        [sys.executable, "-m", "civil.dataset.cli", "check", str(out)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1
    assert bad.stdout.strip() == "data/demo_0/obs/markers: missing"


def test_existing_file_needs_append_and_append_adds_to_it(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    w = DatasetWriter(out, meta())
    w.add(episode(5, 1))
    w.consolidate()
    with pytest.raises(DatasetError, match="--append"):
        DatasetWriter(out, meta())
    other = DatasetMeta(**{**meta().__dict__, "task": "stack"})
    with pytest.raises(DatasetError, match="task"):
        DatasetWriter(out, other, append=True)
    w = DatasetWriter(out, meta(), append=True)
    assert w.counts == (1, 0)
    w.add(episode(6, 2))
    w.consolidate()
    with Dataset(out) as ds:
        assert ds.names() == ["demo_0", "demo_1"]
        assert len(ds.episode("demo_1")) == 6
    assert check(out) == []


def test_appending_nothing_to_a_finished_file_leaves_that_file(tmp_path: Path) -> None:
    """A collection resumed on a complete file adds nothing: the file is put back, not
    rewritten, so a hard link to it (another folder sharing the data) stays one."""
    out = tmp_path / "d.hdf5"
    w = DatasetWriter(out, meta())
    w.add(episode(5, 1))
    w.add(episode(4, 2), play=True)
    w.consolidate()
    shared = tmp_path / "shared.hdf5"
    os.link(out, shared)
    before = out.read_bytes()
    w = DatasetWriter(out, meta(), append=True)
    assert w.counts == (1, 1)
    w.consolidate()
    assert out.stat().st_ino == shared.stat().st_ino and out.stat().st_nlink == 2
    assert out.read_bytes() == before
    assert not (tmp_path / "d.hdf5.parts").exists()
    assert check(out) == []
    w = DatasetWriter(out, meta(), append=True)  # something added: a new file, both kept
    w.add(episode(6, 3))
    w.consolidate()
    assert out.stat().st_ino != shared.stat().st_ino and shared.read_bytes() == before
    with Dataset(out) as ds:
        assert ds.names() == ["demo_0", "demo_1"] and ds.names(True) == ["play_0"]


def test_appending_through_a_symbolic_link_is_refused_and_moves_nothing(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    real = tmp_path / "a" / "d.hdf5"
    w = DatasetWriter(real, meta())
    w.add(episode(5, 1))
    w.consolidate()
    (tmp_path / "b").mkdir()
    link = tmp_path / "b" / "d.hdf5"
    link.symlink_to("../a/d.hdf5")
    with pytest.raises(DatasetError, match="symbolic link"):
        DatasetWriter(link, meta(), append=True)
    assert link.is_symlink() and link.resolve() == real.resolve()
    assert not (tmp_path / "b" / "d.hdf5.parts").exists()
    assert check(real) == []


WRITER_SCRIPT = textwrap.dedent(
    """
    from pathlib import Path
    from tests.dataset.test_format import episode, meta
    from civil.dataset.format import DatasetWriter
    w = DatasetWriter(Path({out!r}), meta(), append=True)
    i = w.counts[0]
    while True:
        w.add(episode(20, i))
        i += 1
        print(i, flush=True)
    """
)


def test_kill_9_at_any_moment_leaves_a_readable_file_and_append_continues(tmp_path: Path) -> None:
    out = tmp_path / "d.hdf5"
    script = WRITER_SCRIPT.format(out=str(out))
    root = Path(__file__).parents[2]
    done_before = 0
    rng = np.random.default_rng(0)
    for _ in range(6):
        proc = subprocess.Popen(
            [sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, cwd=root
        )
        first = proc.stdout.readline()  # at least one more episode written in this run
        assert first, "writer produced nothing"
        time.sleep(float(rng.uniform(0.0, 0.4)))  # then die at an arbitrary moment
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert check(out) == [], check(out)
        with Dataset(out) as ds:
            n = len(ds.names())
        assert n >= int(first) > done_before
        done_before = n


def _finished(out: Path, *lengths: int) -> Path:
    writer = DatasetWriter(out, meta())
    for i, t in enumerate(lengths):
        writer.add(episode(t, i))
    writer.consolidate()
    return out


def test_check_refuses_values_no_arm_can_record(tmp_path: Path) -> None:
    out = _finished(tmp_path / "d.hdf5", 5, 5, 5, 5)
    with h5py.File(out, "a") as f:
        f["data/demo_0/actions"][2, 3] = 1e30  # finite, and absurd
        f["data/demo_1/obs/state"][1, 7] = 5.0  # a gripper 5 m wide
        f["data/demo_2/obs/markers"][1, 0] = -1e6  # a marker 1000 km away (NaN stays allowed)
        f["data/demo_3/actions"][0, 7] = 3.0  # the gripper command is 0 to 1
    problems = check(out)
    assert len(problems) == 4 and all("\n" not in p for p in problems), problems
    assert problems[0].startswith("data/demo_0/actions: 1 values outside the physical bounds")
    assert "step 2 dq4 rad/s = 1e+30 (allowed -10 to 10" in problems[0]
    assert "data/demo_1/obs/state" in problems[1] and "gripper_width m = 5" in problems[1]
    assert "data/demo_2/obs/markers" in problems[2] and "red block x m = -1e+06" in problems[2]
    assert "data/demo_3/actions" in problems[3] and "gripper = 3" in problems[3]
    bad = subprocess.run(
        [sys.executable, "-m", "civil.dataset.cli", "check", str(out)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1 and bad.stdout.count("\n") == 4


def test_bad_prompts_and_a_dangling_external_link_are_one_line_in_info_and_check(
    tmp_path: Path,
) -> None:
    def info_cli(path: Path) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "civil.dataset.cli", "info", str(path)],
            capture_output=True,
            text=True,
        )

    good = _finished(tmp_path / "ok.hdf5", 5)
    prompts = _finished(tmp_path / "p.hdf5", 5)
    with h5py.File(prompts, "a") as f:
        f["data/demo_0"].attrs["prompts"] = "{not json"
    linked = _finished(tmp_path / "x.hdf5", 5)
    with h5py.File(linked, "a") as f:
        f["data/demo_1"] = h5py.ExternalLink("nowhere.h5", "/data/demo_0")
    no_data = tmp_path / "no_data.hdf5"  # the whole of /data, or of /play, linked to nowhere
    with h5py.File(no_data, "w") as f:
        f["data"] = h5py.ExternalLink("nowhere.h5", "/data")
    no_play = tmp_path / "no_play.hdf5"
    with h5py.File(no_play, "w") as f:
        f["data"] = h5py.ExternalLink(str(good), "/data")
        f["play"] = h5py.ExternalLink("nowhere.h5", "/play")
    for path, what in (
        (prompts, "prompts is not a JSON list"),
        (linked, "unreadable"),
        (no_data, "/data unreadable"),
        (no_play, "/play unreadable"),
    ):
        r = info_cli(path)
        assert r.returncode == 2 and r.stdout == "", r.stderr
        assert r.stderr.count("\n") == 1 and what in r.stderr, r.stderr
    assert check(prompts) == ["data/demo_0: prompts is not a JSON list of strings ('{not json')"]
    assert len(check(linked)) == 1 and "data/demo_1: unreadable" in check(linked)[0]
    assert len(check(no_data)) == 1 and "/data unreadable" in check(no_data)[0]
    assert any(p.startswith(f"{no_play}: /play unreadable") for p in check(no_play))
    assert info_cli(good).returncode == 0


HOLDER_SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from tests.dataset.test_format import episode, meta
    from civil.dataset.format import DatasetWriter
    w = DatasetWriter(Path({out!r}), meta(), append=True)
    w.add(episode(5, 100))
    print("holding", flush=True)
    sys.stdin.readline()  # the lock is held until the test says go on
    w.add(episode(6, 101))
    w.consolidate()
    """
)


def test_a_second_writer_is_refused_while_another_process_writes(tmp_path: Path) -> None:
    """Two processes on one file: the second is refused at once, touching nothing, until
    the first has finished; a lock left by a writer killed with -9 stops no one."""
    out = _finished(tmp_path / "d.hdf5", 5)
    root = Path(__file__).parents[2]

    def writer() -> subprocess.Popen:  # a process that writes to ``out`` until told to go on
        return subprocess.Popen(
            [sys.executable, "-c", HOLDER_SCRIPT.format(out=str(out))],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=root,
        )

    holder = writer()
    try:
        assert holder.stdout.readline() == "holding\n"
        index = out.read_bytes()
        with pytest.raises(DatasetBusy, match=rf"another process \(pid {holder.pid}\)"):
            DatasetWriter(out, meta(), append=True)
        assert out.read_bytes() == index
        holder.stdin.write("go on\n")
        holder.stdin.flush()
        assert holder.wait(60) == 0
    finally:
        if holder.poll() is None:
            holder.kill()
    assert not (tmp_path / "d.hdf5.writer.lock").exists() and check(out) == []
    with Dataset(out) as ds:
        assert [len(ds.episode(n)) for n in ds.names()] == [5, 5, 6]
    killed = writer()
    assert killed.stdout.readline() == "holding\n"
    killed.kill()
    killed.wait()
    assert (tmp_path / "d.hdf5.writer.lock").exists()  # left behind, but no longer locked
    w = DatasetWriter(out, meta(), append=True)
    assert w.counts == (4, 0)
    w.consolidate()
    assert not (tmp_path / "d.hdf5.writer.lock").exists()
    with pytest.raises(ValueError, match="closed"):
        w.add(episode(5, 7))


def test_a_writer_refused_for_its_metadata_leaves_the_lock_free(tmp_path: Path) -> None:
    out = _finished(tmp_path / "d.hdf5", 5)
    other = DatasetMeta(**{**meta().__dict__, "task": "stack"})
    with pytest.raises(DatasetError, match="task"):
        DatasetWriter(out, other, append=True)
    assert not (tmp_path / "d.hdf5.writer.lock").exists()
    DatasetWriter(out, meta(), append=True).consolidate()


def test_a_camera_s_mount_is_checked_and_older_files_have_none() -> None:
    """The hand camera's mount (hand_from_camera) is a finite 4x4 or null; a camera written
    before the field (its JSON without it) reads as null."""
    for bad in ([[1.0, 0.0], [0.0, 1.0]], [[float("nan")] * 4] * 4):
        with pytest.raises(ValueError, match="hand_from_camera must be null or a finite 4x4"):
            CameraInfo(84, 84, K, None, bad)
    old = {"width": 84, "height": 84, "K": K, "world_from_camera": None}
    assert CameraInfo(**old).hand_from_camera is None
