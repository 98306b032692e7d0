"""int8 static quantisation calibrated on a dataset: the export is valid and says so, the
runtime loads it and reports it, and a broken calibration is refused in one line."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.common.digest import sha256_file
from civil.export.onnx_export import ExportError, export, quantise_model_dir
from civil.export.quantise import HELD_OUT_EVERY, INT8_ACTION_TOLERANCE_RAD_S
from civil.runtime.app import SHIPPED_MODEL
from civil.runtime.model_dir import verify
from civil.runtime.policy import PolicyRunner
from tests.export.test_export import make_checkpoint


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "civil.export.cli", *args], capture_output=True, text=True
    )


@pytest.fixture(scope="module")
def int8_shipped(tiny_pick_dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("int8") / "pick-int8"
    r = _cli(str(SHIPPED_MODEL), "--int8", "--calibrate", str(tiny_pick_dataset), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "int8-static encoders" in r.stdout and "held-out frames" in r.stdout, r.stdout
    return out


def test_the_int8_export_is_valid_and_its_metadata_says_so(
    int8_shipped: Path, tiny_pick_dataset: Path
) -> None:
    meta, _ = verify(int8_shipped)
    assert meta.precision == "int8-static"
    cal = meta.calibration
    assert cal["dataset_sha256"] == sha256_file(tiny_pick_dataset)
    assert cal["frames"] > 100 and cal["held_out_frames"] > 10
    assert cal["held_out_episodes"] == ["demo_4"]  # every HELD_OUT_EVERY-th demonstration
    assert cal["action_tolerance_rad_s"] == INT8_ACTION_TOLERANCE_RAD_S
    ops = {n.op_type for n in _graph(int8_shipped / "static_encoder.onnx").node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    # the policy graph is the float32 one, untouched but for the metadata it carries
    assert not {"QuantizeLinear"} & {n.op_type for n in _graph(int8_shipped / "policy.onnx").node}
    assert verify(SHIPPED_MODEL)[0].precision == "float32"
    r = _cli("--check", str(int8_shipped))
    assert r.returncode == 0 and "int8-static)" in r.stdout, r.stdout + r.stderr


def _graph(path: Path):
    import onnx

    return onnx.load(str(path)).graph


def test_the_runtime_loads_the_int8_model_and_reports_it(
    int8_shipped: Path, tiny_pick_dataset: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level("INFO", logger="civil.runtime.policy"):
        runner = PolicyRunner(int8_shipped)
    assert runner.precision == "int8-static"
    line = runner.meta.describe()
    assert "int8-static encoders calibrated on" in line and tiny_pick_dataset.name in line
    assert any(line in r.getMessage() for r in caplog.records)
    with h5py.File(tiny_pick_dataset, "r") as f:
        obs = f["data/demo_4/obs"]
        static, ego, state = obs["static_image"][5], obs["ego_image"][5], obs["state"][5]
    float_runner = PolicyRunner(SHIPPED_MODEL)
    actions = []
    for r in (runner, float_runner):
        r.push(state, r.encode_static(static), r.encode_ego(ego))
        actions.append(r.act())
    assert np.all(np.isfinite(actions[0]))
    assert np.max(np.abs(actions[0][:7] - actions[1][:7])) <= INT8_ACTION_TOLERANCE_RAD_S


def _spoilt_copy(src: Path, dst: Path, how: str) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        demos = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        calib = [
            f"data/{n}" for i, n in enumerate(demos) if i % HELD_OUT_EVERY != HELD_OUT_EVERY - 1
        ]
        calib += [f"play/{n}" for n in f.get("play", {})]
        if how == "blank":  # every calibration frame black: ranges of nothing
            for g in calib:
                for k in ("static_image", "ego_image"):
                    d = f[f"{g}/obs/{k}"]
                    d[...] = np.zeros(d.shape, d.dtype)  # a scalar broadcasts chunk by chunk: slow
        else:  # one frame of NaN, in images stored as float
            key = f"{calib[0]}/obs/static_image"
            pixels = f[key][()].astype(np.float32)
            pixels[0] = np.nan
            del f[key]
            f[key] = pixels
    return dst


@pytest.mark.parametrize(
    ("how", "said"),
    [
        ("blank", "int8 parity check failed: the action error against float32"),
        ("nan", "camera frames must be uint8 images, these hold NaN or inf"),
    ],
)
def test_a_broken_calibration_is_one_line_and_exports_nothing(
    tiny_pick_dataset: Path, tmp_path: Path, how: str, said: str
) -> None:
    data = _spoilt_copy(tiny_pick_dataset, tmp_path / f"{how}.hdf5", how)
    out = tmp_path / "out"
    r = _cli(str(SHIPPED_MODEL), "--int8", "--calibrate", str(data), "--out", str(out))
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and said in r.stderr, r.stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [data.name]


def test_int8_from_a_checkpoint_needs_calibration_frames(tmp_path: Path) -> None:
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")  # dataset not at hand
    with pytest.raises(ExportError, match="int8 needs calibration frames: give --calibrate"):
        export(ck, tmp_path / "q", int8=True)
    assert not (tmp_path / "q").exists()


def test_int8_from_a_checkpoint_calibrates_on_the_dataset(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")
    report = export(ck, tmp_path / "q", int8=True, calibrate=tiny_pick_dataset)
    assert report.precision == "int8-static"
    assert report.int8["action_max_abs_error_rad_s"] <= INT8_ACTION_TOLERANCE_RAD_S
    meta, _ = verify(tmp_path / "q")
    assert meta.precision == "int8-static" and meta.calibration["frames"] > 0


def test_an_int8_model_is_not_quantised_again(int8_shipped: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="its encoders are int8-static"):
        quantise_model_dir(int8_shipped, tmp_path / "again", Path("/nonexistent.hdf5"))
