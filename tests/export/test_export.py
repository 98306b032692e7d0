"""civil-export: parity with torch for every method and encoder, --check, clean refusals."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from civil.export.onnx_export import PARITY_TOLERANCE, ExportError, export
from civil.runtime.model_dir import META_FILE, ModelDirError, verify
from civil.trainer.checkpoint import CheckpointError, save_checkpoint
from civil.trainer.config import METHODS, preset
from civil.trainer.model import CivilModel

K = [[180.0, 0, 100], [0, 180.0, 100], [0, 0, 1]]
META = {
    "task": "pick",
    "frame_rate_hz": 10.0,
    "cameras": {
        "static": {"width": 200, "height": 200, "K": K, "world_from_camera": np.eye(4).tolist()},
        "ego": {"width": 84, "height": 84, "K": K, "world_from_camera": None},
    },
    "marker_dim": 6,
    "marked": ["red block"],
    "relevant": ["red block"],
    "method": "civil",
    "history": 4,
    "dataset": "/nonexistent.hdf5",
}


def make_checkpoint(path: Path, method: str, encoder: str) -> Path:
    size = {"static_size": (64, 64), "ego_size": (48, 48)} if encoder == "resnet18" else {}
    cfg = preset("paper" if encoder == "resnet18" else "fast", method, **size)
    torch.manual_seed(0)
    model = CivilModel(cfg.model, with_causal=cfg.switches.phase2)
    model.action_std.fill_(0.5)
    model.marker_mean.fill_(0.3)
    save_checkpoint(path, model.eval(), cfg, {**META, "method": method}, {"epoch": []})
    return path


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("encoder", ["small_cnn", "resnet18"])
def test_parity_within_tolerance(tmp_path: Path, method: str, encoder: str) -> None:
    ck = make_checkpoint(tmp_path / "model.pt", method, encoder)
    report = export(ck, tmp_path / "out")
    assert set(report.parity_max_abs) == {
        "static_encoder.explicit",
        "static_encoder.implicit",
        "static_encoder.markers",
        "ego_encoder.ego",
        "policy.action",
    }
    assert max(report.parity_max_abs.values()) <= PARITY_TOLERANCE
    meta, sessions = verify(tmp_path / "out")
    assert meta.method == method and meta.policy_rate_hz == 10.0 and meta.window == 5
    assert meta.graphs["static_encoder"].inputs[0].shape == (1, 200, 200, 3)
    assert meta.common["franka_limits"]["dq_max"][0] == 2.175
    action = sessions["policy"].run(
        None, {t.name: np.zeros(t.shape, np.float32) for t in meta.graphs["policy"].inputs}
    )[0]
    assert action.shape == (1, 8)


@pytest.mark.parametrize(
    "structure",
    [{"marker_select": False, "select_target_weight": 0.0}, {"marker_select": True}],
    ids=["one explicit token", "marker select"],
)
def test_the_policy_structures_export_with_parity(tmp_path: Path, structure: dict) -> None:
    cfg = preset("fast", "civil", marker_dim=12, **structure)
    torch.manual_seed(0)
    model = CivilModel(cfg.model, with_causal=True)
    if model.policy.select is not None:  # a gate that chooses, not the mean it starts at
        torch.nn.init.normal_(model.policy.select.weight, std=1.0)
    meta = {**META, "marker_dim": 12, "marked": ["blue block", "pink block"]}
    save_checkpoint(tmp_path / "model.pt", model.eval(), cfg, meta, {"epoch": []})
    report = export(tmp_path / "model.pt", tmp_path / "out")
    assert max(report.parity_max_abs.values()) <= PARITY_TOLERANCE
    meta_out, _ = verify(tmp_path / "out")
    assert meta_out.graphs["policy"].inputs[1].shape == (1, 5, 12)


@pytest.fixture
def exported(tmp_path: Path) -> Path:
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")
    export(ck, tmp_path / "out")
    return tmp_path / "out"


def _check(directory: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "civil.export.cli", "--check", str(directory)],
        capture_output=True,
        text=True,
    )


def test_check_passes_a_good_directory(exported: Path) -> None:
    r = _check(exported)
    assert r.returncode == 0, r.stderr
    assert "ok (civil, pick, 10 Hz, history 4, float32)" in r.stdout


def test_check_catches_a_deleted_file(exported: Path) -> None:
    (exported / "ego_encoder.onnx").unlink()
    r = _check(exported)
    assert (
        r.returncode == 1 and "ego_encoder.onnx: missing" in r.stderr and r.stderr.count("\n") == 1
    )


def test_check_catches_a_tampered_shape(exported: Path) -> None:
    doc = json.loads((exported / META_FILE).read_text())
    doc["graphs"]["policy"]["inputs"][0]["shape"] = [1, 3, 8]
    (exported / META_FILE).write_text(json.dumps(doc))
    # refused by the metadata's own check (the policy's window against the history) before
    # the graphs are compared
    with pytest.raises(ModelDirError, match=r"the history needs \(1, 5, n\)"):
        verify(exported)
    assert _check(exported).returncode == 1


def test_check_catches_a_metadata_mismatch(exported: Path) -> None:
    doc = json.loads((exported / META_FILE).read_text())
    doc["common"]["policy_rate_hz"] = 30.0
    (exported / META_FILE).write_text(json.dumps(doc))
    with pytest.raises(ModelDirError, match="embedded metadata does not match"):
        verify(exported)


def test_check_catches_an_altered_file(exported: Path) -> None:
    path = exported / "policy.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelDirError, match="SHA-256"):
        verify(exported)


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_bad_inputs_give_one_line_and_leave_nothing(tmp_path: Path) -> None:
    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "civil.export.cli", *args], capture_output=True, text=True
        )

    r = run(str(tmp_path / "missing.pt"), "--out", str(tmp_path / "a"))
    assert r.returncode == 2 and "no such file" in r.stderr and r.stderr.count("\n") == 1
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 100)
    r = run(str(junk), "--out", str(tmp_path / "b"))
    assert r.returncode == 2 and "not a torch checkpoint" in r.stderr
    old = tmp_path / "old.pt"
    torch.save({"format": "civil-checkpoint", "format_version": 99}, old)
    with pytest.raises(CheckpointError, match="format 99"):
        export(old, tmp_path / "c")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("keep me")
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")
    with pytest.raises(ExportError, match="other content"):
        export(ck, busy)
    assert (busy / "notes.txt").read_text() == "keep me"
    assert (
        not (tmp_path / "a").exists()
        and not (tmp_path / "b").exists()
        and not (tmp_path / "c").exists()
    )
    assert _leftovers(tmp_path) == []


def test_re_export_replaces_a_previous_export(tmp_path: Path) -> None:
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")
    export(ck, tmp_path / "out")
    first = (tmp_path / "out" / META_FILE).read_text()
    make_checkpoint(tmp_path / "model.pt", "bc", "small_cnn")
    export(tmp_path / "model.pt", tmp_path / "out")
    assert (tmp_path / "out" / META_FILE).read_text() != first
    assert verify(tmp_path / "out")[0].method == "bc"
    assert _leftovers(tmp_path) == []


def _export_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "civil.export.cli", *args], capture_output=True, text=True
    )


@pytest.mark.parametrize("spoilt", ["every weight", "the action scale"])
def test_a_model_whose_outputs_are_nan_fails_parity_and_is_not_exported(
    tmp_path: Path, spoilt: str
) -> None:
    """NaN == NaN is no parity: max(0.0, nan) is 0.0, and an all-NaN model once exported."""
    cfg = preset("fast", "civil")
    model = CivilModel(cfg.model, with_causal=True)
    with torch.no_grad():
        if spoilt == "every weight":
            for p in model.parameters():
                p.fill_(float("nan"))
        else:
            model.action_std.fill_(float("nan"))
    save_checkpoint(tmp_path / "model.pt", model.eval(), cfg, META, {"epoch": []})
    r = _export_cli(str(tmp_path / "model.pt"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and "is not finite (NaN or inf)" in r.stderr, r.stderr
    if spoilt == "the action scale":
        assert "policy output action" in r.stderr
    assert not (tmp_path / "out").exists() and _leftovers(tmp_path) == []


def test_check_refuses_a_directory_whose_outputs_are_nan(exported: Path) -> None:
    import onnx
    from onnx import numpy_helper

    from civil.common.digest import sha256_file

    path = exported / "policy.onnx"
    graph = onnx.load(str(path))
    for i, init in enumerate(graph.graph.initializer):
        w = numpy_helper.to_array(init)
        if w.dtype == np.float32:
            new = numpy_helper.from_array(np.full_like(w, np.nan), init.name)
            graph.graph.initializer[i].CopyFrom(new)
    onnx.save(graph, str(path))
    doc = json.loads((exported / META_FILE).read_text())
    doc["graphs"]["policy"]["sha256"] = sha256_file(path)  # a consistent directory
    (exported / META_FILE).write_text(json.dumps(doc))
    verify(exported)  # files and metadata agree: only running it shows the NaN
    r = _check(exported)
    assert r.returncode == 1 and r.stdout == "", r.stdout
    assert (
        r.stderr
        == "civil-export: policy: output action is not finite (NaN or inf) on zero inputs\n"
    )


@pytest.mark.parametrize(
    ("meta", "message"),
    [
        ({}, "metadata has no task"),
        ({**META, "frame_rate_hz": 0.0}, "frame_rate_hz must be a positive number of Hz"),
        ({**META, "cameras": {"static": META["cameras"]["static"]}}, "camera 'ego' missing"),
        (
            {**META, "cameras": {**META["cameras"], "ego": {**META["cameras"]["ego"], "width": 0}}},
            "camera 'ego' CameraInfo size must be positive",
        ),
    ],
    ids=["empty", "no rate", "no ego camera", "zero width"],
)
def test_a_checkpoint_with_incomplete_metadata_is_one_line(
    tmp_path: Path, meta: dict, message: str
) -> None:
    cfg = preset("fast", "civil")
    model = CivilModel(cfg.model, with_causal=True)
    save_checkpoint(tmp_path / "model.pt", model.eval(), cfg, meta, {"epoch": []})
    r = _export_cli(str(tmp_path / "model.pt"), "--out", str(tmp_path / "out"))
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stderr.count("\n") == 1 and message in r.stderr, r.stderr
    assert not (tmp_path / "out").exists() and _leftovers(tmp_path) == []


def test_the_model_directory_gets_the_umask_s_permissions_not_0700(tmp_path: Path) -> None:
    ck = make_checkpoint(tmp_path / "model.pt", "civil", "small_cnn")
    old = os.umask(0o022)
    try:
        export(ck, tmp_path / "out")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
