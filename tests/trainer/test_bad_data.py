"""civil-train refuses a dataset that civil-data check refuses, before it trains: one line
on stderr, exit 2, no checkpoint."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.dataset.format import DatasetWriter, check
from civil.trainer.cli import check_data, main
from tests.dataset.test_format import episode, meta


def dataset(path: Path) -> Path:
    """Three short demonstrations and a play episode that pass civil-data check."""
    writer = DatasetWriter(path, meta())
    for i in range(3):
        writer.add(episode(6, i))
    writer.add(episode(6, 9, play=True), play=True)
    writer.consolidate()
    return path


def _replace(f: h5py.File, key: str, value: np.ndarray) -> None:
    del f[key]
    f[key] = value


def nan_actions(f: h5py.File) -> None:
    f["data/demo_1/actions"][2, 0] = np.nan


def huge_actions(f: h5py.File) -> None:
    f["data/demo_1/actions"][:, :7] = 1e30


def empty_demonstration(f: h5py.File) -> None:
    g = f["data/demo_1"]
    per_step = [k for k in ("actions", "rewards", "dones") if k in g]  # robomimic's too
    for key in [f"obs/{k}" for k in g["obs"]] + per_step:
        _replace(f, f"data/demo_1/{key}", np.zeros((0, *g[key].shape[1:]), g[key].dtype))
    g.attrs["num_samples"] = 0


def float_images(f: h5py.File) -> None:
    images = f["data/demo_1/obs/static_image"][()]
    _replace(f, "data/demo_1/obs/static_image", images.astype(np.float32) / 255)


def no_state(f: h5py.File) -> None:
    del f["data/demo_1/obs/state"]


def no_actions(f: h5py.File) -> None:
    del f["data/demo_1/actions"]


BAD: dict[str, tuple[Callable[[h5py.File], None], str]] = {
    "NaN actions": (nan_actions, "data/demo_1/actions: 1 NaN/inf values"),
    "actions of 1e30": (huge_actions, "data/demo_1/actions: 42 values outside the physical"),
    "an empty demonstration": (empty_demonstration, "data/demo_1: empty episode"),
    "float images": (float_images, "static_image: dtype float32, expected uint8"),
    "no obs/state": (no_state, "data/demo_1/obs/state: missing"),
    "no actions": (no_actions, "data/demo_1/actions: missing"),
}


def test_the_good_file_passes(tmp_path: Path) -> None:
    good = dataset(tmp_path / "good.hdf5")
    assert check(good) == []
    check_data(good)  # no exception


@pytest.mark.parametrize("damage", BAD, ids=list(BAD))
def test_civil_train_refuses_bad_data_in_one_line_before_training(
    damage: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    spoil, message = BAD[damage]
    data = dataset(tmp_path / "d.hdf5")
    with h5py.File(data, "a") as f:
        spoil(f)
    out = tmp_path / "model.pt"
    code = main([str(data), "--out", str(out), "--epochs", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith(f"civil-train: {data}: "), err
    assert message in err, err
    assert not out.exists() and not out.with_suffix(".pt.state").exists()


def test_the_refusal_is_one_line_on_the_console_and_counts_the_other_problems(
    tmp_path: Path,
) -> None:
    data = dataset(tmp_path / "d.hdf5")
    with h5py.File(data, "a") as f:
        huge_actions(f)
        no_state(f)  # the same demonstration: a second problem
    out = tmp_path / "model.pt"
    r = subprocess.run(
        [sys.executable, "-m", "civil.trainer", str(data), "--out", str(out), "--epochs", "1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert "data/demo_1/obs/state: missing" in r.stderr
    assert f"(and 1 more problem: civil-data check {data})" in r.stderr
    assert not out.exists()
