"""civil-record against a real civil-sim (with its ground truth) on loopback: scripted and
keyboard teleoperation, discard, a recorder killed mid-episode, and training on the result.

Each run loads the language grounding's model in its helper process (about 8 s on an idle
CPU), so these tests are slow; they run the simulator against the wall clock.
"""

from __future__ import annotations

import contextlib
import json
import os
import pty
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.dataset.format import check
from civil.record.kinematics import grasp_point
from civil.runtime.protocol import JointState, Keys
from civil.runtime.telemetry import EPISODE_TICK
from civil.runtime.transport import Latest, ZenohSettings, free_endpoint, open_client_session
from tests.runtime.test_telemetry import column_values, read_recording

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

ROBOT = "recbot"
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def sim() -> str:
    """A civil-sim that publishes its ground truth; yields its endpoint."""
    endpoint = free_endpoint()
    proc_args = ["--zenoh-endpoint", endpoint]
    proc = subprocess.Popen(
        [sys.executable, "-m", "civil.record.sim_truth", "--robot", ROBOT, *proc_args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=ENV,
    )
    session = open_client_session(ZenohSettings(endpoint=endpoint, connect_timeout_s=20.0))
    try:
        states = Latest(session, Keys(ROBOT).state, JointState.decode)
        assert states.wait(timeout=30.0) is not None, proc.stderr.read().decode()[-2000:]
        states.close()
    finally:
        session.close()
    yield endpoint
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _record_cmd(endpoint: str, out: Path, teleop: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "civil.record.cli",
        "--attach",
        ROBOT,
        "--zenoh-endpoint",
        endpoint,
        "--task",
        "pick",
        "--out",
        str(out),
        "--teleop",
        teleop,
        *extra,
    ]


def _script(path: Path, lines: list[dict]) -> str:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return f"script:{path}"


DOWN = [0.0, 0.0, -0.06, 0.0, 0.0, 0.0]
UP = [0.0, 0.0, 0.06, 0.0, 0.0, 0.0]
STILL = [0.0] * 6


def _demo(t0: float) -> list[dict]:
    """Down, close the gripper, up: a teleoperated grasp's shape, 3 s."""
    return [
        {"t": t0, "key": "start"},
        {"t": t0 + 0.1, "twist": DOWN, "gripper": 0},
        {"t": t0 + 1.2, "twist": STILL, "gripper": 1},
        {"t": t0 + 1.7, "twist": UP},
    ]


def test_scripted_teleop_makes_a_dataset_that_checks_and_trains(sim: str, tmp_path: Path) -> None:
    out = tmp_path / "teleop.hdf5"
    lines = [
        *_demo(0.2),
        {"t": 3.0, "key": "save"},
        *_demo(3.3),
        {"t": 5.8, "silent": True},  # the device stops sending: the arm must stop
        {"t": 7.5, "key": "save"},
        {"t": 7.8, "key": "start"},
        {"t": 7.9, "twist": DOWN},
        {"t": 8.8, "key": "discard"},  # leaves nothing behind
        {"t": 9.0, "key": "quit"},
    ]
    session = open_client_session(ZenohSettings(endpoint=sim, connect_timeout_s=20.0))
    speeds: list[tuple[float, float]] = []  # (local receipt time, fastest joint rad/s)
    states = Latest(
        session,
        Keys(ROBOT).state,
        JointState.decode,
        lambda m: speeds.append((time.monotonic(), float(np.abs(m.dq).max()))),
    )
    rrd = tmp_path / "live.rrd"
    proc = subprocess.Popen(
        _record_cmd(sim, out, _script(tmp_path / "s.jsonl", lines), "--rerun", f"save:{rrd}"),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    said: list[tuple[float, str]] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            said.append((time.monotonic(), line))
        proc.wait(300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        states.close()
        session.close()
    stdout = "".join(line for _, line in said)
    assert proc.returncode == 0, stdout + proc.stderr.read()[-3000:]
    halted = next(t for t, line in said if line.startswith("arm stopped (stale_action"))
    saved = next(t for t, line in said if line.startswith("saved demo_1"))
    # Silent: the controller ramps the arm to rest, and it stays there.
    after = [v for t, v in speeds if halted + 1.0 < t < saved]
    assert after and max(after) < 1e-2, after
    r = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, "")
    assert "saved demo_0" in r.stdout and "saved demo_1" in r.stdout, r.stdout
    assert "arm stopped (stale_action" in r.stdout, r.stdout
    assert "discarded: episode of seed 2 dropped" in r.stdout, r.stdout
    assert check(out) == []
    assert not out.with_name(out.name + ".parts").exists()
    assert not out.with_name(out.name + ".writer.lock").exists()
    with h5py.File(out) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]  # the discarded one is nowhere
        for name, seed in (("demo_0", 0), ("demo_1", 1)):
            g = f[f"data/{name}"]
            assert g.attrs["source_index"] == seed and g.attrs["teleop"] == "script"
            q = g["obs/state"][:, :7].astype(float)
            z = np.array([grasp_point(qi)[2] for qi in q])
            low = int(np.argmin(z))
            # Frames come at the camera rate only on an idle computer: few on a loaded one.
            assert len(z) >= 4, z
            assert z[0] - z[low] > 0.02, z  # went down ...
            assert z[-1] - z[low] > 0.005, z  # ... and up again
            a = g["actions"][()]
            assert a[0, 7] == 0 and a[-1, 7] == 1  # the gripper closed on the way
            assert g["obs/markers"].shape[1] == 6 and not np.isnan(g["obs/markers"][0]).any()
            assert g["obs/static_mask"][()].any()  # the red block's box
        assert "stale_action" in f["data/demo_1"].attrs["arm_stopped"]
        frames = len(f["data/demo_0/actions"]) + len(f["data/demo_1/actions"])
    # The live view: the recorded frames, the arm, the scene from the simulator, the
    # recorder's lines as events.
    rec = read_recording(rrd)
    assert "EncodedImage:blob" in rec["/world/static_camera/image"]["columns"]
    assert "EncodedImage:blob" in rec["/world/hand_camera/image"]["columns"]
    assert len(column_values(rec["/robot/q"], EPISODE_TICK)) >= frames
    assert "Boxes3D:half_sizes" in rec["/world/scene/red_block"]["columns"]
    events = str(column_values(rec["/events"], "TextLog:text"))
    assert "saved demo_0" in events and "arm stopped (stale_action" in events, events
    # It trains: one epoch of BC on the two demonstrations.
    model = tmp_path / "m" / "model.pt"
    t = subprocess.run(
        [
            sys.executable,
            "-m",
            "civil.trainer",
            str(out),
            "--method",
            "bc",
            "--out",
            str(model),
            "--epochs",
            "1",
            "--set",
            "train.phase1_play_frames=0",
            "--set",
            "train.precise_norm=false",
            "--no-progress",
            "--threads",
            "1",
        ],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert t.returncode == 0, t.stderr[-3000:]
    assert model.is_file()


def test_a_human_style_script_keeps_its_successes_and_moves_on_past_its_failures(
    sim: str, tmp_path: Path
) -> None:
    """civil.record.script_expert's pick with a steady hand (noise 0) lifts the block:
    ``keep`` saves it; an episode that lifts nothing is dropped by ``keep``, and the next
    start records the next scenario, not the dropped one again."""
    from civil.record.script_expert import pick_script
    from civil.sim_robot.tasks import sample_scenario
    from civil.sim_robot.world import HOME_Q

    expert = pick_script(
        [sample_scenario("pick", "train", 0)], 0.0, np.random.default_rng(0), HOME_Q
    )
    assert expert[-1] == {"t": expert[-1]["t"], "key": "quit"}
    t = expert[-1]["t"]
    lines = [
        *expert[:-1],
        {"t": t + 0.2, "key": "start"},  # seed 1: nothing moves
        {"t": t + 0.3, "twist": STILL, "gripper": 0},
        {"t": t + 1.0, "key": "keep"},
        {"t": t + 1.2, "key": "start"},  # seed 2, not seed 1 again
        {"t": t + 1.5, "key": "quit"},
    ]
    out = tmp_path / "human.hdf5"
    r = subprocess.run(
        _record_cmd(sim, out, _script(tmp_path / "s.jsonl", lines)),
        capture_output=True, text=True, env=ENV, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert "seed 0, success yes" in r.stdout and "saved demo_0" in r.stdout, r.stdout
    assert "not a success: episode of seed 1 dropped" in r.stdout, r.stdout
    assert "recording: pick seed 2" in r.stdout, r.stdout
    assert check(out) == []
    with h5py.File(out) as f:
        assert sorted(f["data"]) == ["demo_0"]
        assert f["data/demo_0"].attrs["success"]


def _read_until(fd: int, text: str, timeout: float, seen: list[str]) -> None:
    deadline = time.monotonic() + timeout
    while text not in "".join(seen):
        left = deadline - time.monotonic()
        assert left > 0, f"no {text!r} in: {''.join(seen)[-2000:]}"
        if select.select([fd], [], [], min(left, 0.5))[0]:
            try:
                seen.append(os.read(fd, 4096).decode(errors="replace"))
            except OSError:
                break


@contextlib.contextmanager
def _on_a_terminal(cmd: list[str]) -> Iterator[tuple[subprocess.Popen, int]]:
    """``cmd`` started on a pseudo-terminal (its stdin, stdout and stderr): the process and
    the terminal's master end; killed if still running at the end, the terminal closed."""
    master, slave = pty.openpty()
    proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=ENV, close_fds=True)
    os.close(slave)
    try:
        yield proc, master
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)


def test_keyboard_teleop_through_a_pseudo_terminal(sim: str, tmp_path: Path) -> None:
    out = tmp_path / "keys.hdf5"
    seen: list[str] = []
    with _on_a_terminal(_record_cmd(sim, out, "keyboard")) as (proc, master):
        _read_until(master, "Enter starts an episode", 180, seen)
        os.write(master, b"\r")
        _read_until(master, "recording:", 30, seen)
        for _ in range(15):  # a held key: the terminal repeats it
            os.write(master, b"u")
            time.sleep(0.1)
        os.write(master, b" ")
        time.sleep(0.5)
        os.write(master, b"s")
        _read_until(master, "saved demo_0", 60, seen)
        os.write(master, b"q")
        assert proc.wait(60) == 0, "".join(seen)[-2000:]
    assert check(out) == []
    with h5py.File(out) as f:
        g = f["data/demo_0"]
        assert g.attrs["teleop"] == "keyboard"
        z = [grasp_point(q)[2] for q in g["obs/state"][:, :7].astype(float)]
    assert z[-1] - z[0] > 0.05, z  # u: up, 0.08 m/s for about 1.5 s


def test_prompt_ask_reads_each_episodes_prompt_from_the_keyboards_terminal(
    sim: str, tmp_path: Path
) -> None:
    """--prompt ask with the keyboard teleop: the terminal is the prompt's while it is
    typed. The prompts hold the episode keys (s saves, d discards, q quits) and motion keys
    (i, k, u, l): none may act, and each episode keeps its own prompt."""
    out = tmp_path / "asked.hdf5"
    seen: list[str] = []
    prompts = ["quickly pick up the red block", "lift the red cube, slowly"]
    with _on_a_terminal(_record_cmd(sim, out, "keyboard", "--prompt", "ask")) as (proc, master):
        _read_until(master, "Enter starts an episode", 180, seen)
        for n, prompt in enumerate(prompts):
            seen.clear()  # what comes after this key
            os.write(master, b"\r")
            _read_until(master, "prompt for this episode", 30, seen)
            os.write(master, prompt.encode() + b"\r")
            _read_until(master, f"prompt {prompt!r}", 60, seen)  # recording
            time.sleep(1.0)
            os.write(master, b"s")
            _read_until(master, f"saved demo_{n}", 60, seen)
        os.write(master, b"q")
        assert proc.wait(60) == 0, "".join(seen)[-2000:]
    assert check(out) == []
    with h5py.File(out) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]
        for n, prompt in enumerate(prompts):
            g = f[f"data/demo_{n}"]
            assert json.loads(g.attrs["prompts"]) == [prompt]
            assert "red block" in json.loads(g.attrs["relevant"])
            q = g["obs/state"][:, :7].astype(float)
            assert np.abs(q - q[0]).max() < 0.01  # no key of the prompt moved the arm


def test_killing_the_recorder_mid_episode_keeps_every_saved_episode(
    sim: str, tmp_path: Path
) -> None:
    out = tmp_path / "killed.hdf5"
    lines = [
        *_demo(0.2),
        {"t": 3.0, "key": "save"},
        {"t": 3.3, "key": "start"},
        {"t": 3.4, "twist": [0.02, 0.0, 0.0, 0.0, 0.0, 0.0]},
        {"t": 60.0, "key": "save"},  # never reached: killed before
    ]
    proc = subprocess.Popen(
        _record_cmd(sim, out, _script(tmp_path / "s.jsonl", lines)),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    try:
        assert proc.stdout is not None
        recordings = 0
        for line in proc.stdout:
            recordings += line.startswith("recording:")
            if recordings == 2:
                break
        time.sleep(1.0)  # mid-episode
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert check(out) == [], check(out)
    with h5py.File(out) as f:
        assert list(f["data"]) == ["demo_0"]
    # The next session takes the lock the dead one left and appends to the same file.
    again = [{"t": 0.2, "key": "start"}, {"t": 1.5, "key": "save"}, {"t": 1.8, "key": "quit"}]
    r = subprocess.run(
        _record_cmd(sim, out, _script(tmp_path / "again.jsonl", again), "--append"),
        capture_output=True,
        text=True,
        env=ENV,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert check(out) == []
    with h5py.File(out) as f:
        assert sorted(f["data"]) == ["demo_0", "demo_1"]
        assert f["data/demo_1"].attrs["source_index"] == 1  # the next scenario


def test_the_recorder_does_not_import_torch() -> None:
    code = (
        "import sys, civil.record.cli, civil.record.recorder;"
        "assert 'torch' not in sys.modules, 'torch'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env=ENV)
