"""Model directories: only plain file names inside the directory, every file the graphs
read hashed (ONNX external data too), every metadata field checked before anything starts."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from civil.runtime.app import SHIPPED_MODEL
from civil.runtime.model_dir import META_FILE, ModelDirError, verify


def _copy(tmp_path: Path, edit=None, name: str = "m") -> Path:
    out = tmp_path / name
    shutil.copytree(SHIPPED_MODEL, out)
    if edit is not None:
        doc = json.loads((out / META_FILE).read_text())
        edit(doc)
        (out / META_FILE).write_text(json.dumps(doc))
    return out


def _set(path: str, value):
    def edit(doc: dict) -> None:
        *keys, last = path.split(".")
        node = doc
        for k in keys:
            node = node[k]
        if value is KeyError:
            del node[last]
        else:
            node[last] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "said"),
    [
        (_set("common.cameras.static", KeyError), "cameras must be exactly"),
        (_set("common.cameras.static.width", 0), "width must be an integer from 1"),
        (_set("common.cameras.ego.height", "84"), "height must be an integer"),
        (_set("common.cameras.static.K", [[1, 0], [0, 1]]), "K must be a 3x3"),
        (_set("common.cameras.ego.hand_from_camera", [[1, 0], [0, 1]]), "hand_from_camera must"),
        (_set("common.cameras.static.world_from_camera", "eye"), "world_from_camera must"),
        (_set("common.history", 9), "the history needs (1, 10, n)"),
        (_set("common.history", -1), "history must be an integer from 0"),
        (_set("common.history", True), "history must be an integer"),
        (_set("common.marker_dim", 5), "marker_dim must be a multiple of 6"),
        (_set("common.task", ""), "task must be a non-empty string"),
        (_set("graphs.policy.sha256", "abc"), "no SHA-256"),
        (_set("graphs.policy.file", "/etc/passwd"), "plain file name"),
        (_set("graphs.policy.file", "../other/policy.onnx"), "plain file name"),
        (_set("graphs.policy.file", ".."), "plain file name"),
    ],
)
def test_bad_metadata_is_refused_before_anything_starts(tmp_path: Path, edit, said: str) -> None:
    _copy(tmp_path, name="other")  # a sibling a traversal could reach
    with pytest.raises(ModelDirError) as err:
        verify(_copy(tmp_path, edit))
    assert said in str(err.value), err.value


def test_a_file_that_leads_outside_the_directory_is_refused(tmp_path: Path) -> None:
    model = _copy(tmp_path)
    outside = tmp_path / "elsewhere.onnx"
    shutil.move(model / "policy.onnx", outside)
    (model / "policy.onnx").symlink_to(outside)
    with pytest.raises(ModelDirError, match="leads outside the model directory"):
        verify(model)


def _with_external_data(tmp_path: Path) -> tuple[Path, str]:
    """The shipped model with its policy's weights in an external-data file."""
    import onnx

    model = _copy(tmp_path)
    m = onnx.load(str(model / "policy.onnx"))
    onnx.save(
        m,
        str(model / "policy.onnx"),
        save_as_external_data=True,
        all_tensors_to_one_file=True,
        location="policy.weights",
        size_threshold=4096,
    )
    doc = json.loads((model / META_FILE).read_text())
    doc["graphs"]["policy"]["sha256"] = hashlib.sha256(
        (model / "policy.onnx").read_bytes()
    ).hexdigest()
    (model / META_FILE).write_text(json.dumps(doc))
    return model, hashlib.sha256((model / "policy.weights").read_bytes()).hexdigest()


def test_onnx_external_data_is_hashed_like_every_file(tmp_path: Path) -> None:
    model, digest = _with_external_data(tmp_path)
    # Undeclared, it is never read: onnxruntime sees only files whose hash was checked.
    with pytest.raises(ModelDirError, match="onnxruntime cannot load it"):
        verify(model)
    doc = json.loads((model / META_FILE).read_text())
    doc["graphs"]["policy"]["external_data"] = {"policy.weights": digest}
    (model / META_FILE).write_text(json.dumps(doc))
    _meta, sessions = verify(model)
    assert "policy" in sessions
    weights = bytearray((model / "policy.weights").read_bytes())
    weights[100] ^= 0xFF
    (model / "policy.weights").write_bytes(bytes(weights))
    with pytest.raises(ModelDirError, match=r"policy\.weights: contents differ"):
        verify(model)


def test_civil_run_refuses_a_bad_model_in_one_line(tmp_path: Path) -> None:
    model = _copy(tmp_path, _set("common.cameras.static", KeyError))
    r = subprocess.run(
        [sys.executable, "-m", "civil.runtime.cli", "--model", str(model)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "cameras" in r.stderr, r.stderr
