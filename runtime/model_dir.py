"""The contract between training and the robot: a directory of ONNX files and their metadata.

    <dir>/civil_model.json      everything below, plus each file's SHA-256
    <dir>/static_encoder.onnx   uint8 (1, H, W, 3) static image -> explicit, implicit, markers
    <dir>/ego_encoder.onnx      uint8 (1, h, w, 3) hand image   -> ego
    <dir>/policy.onnx           state, explicit, static, ego windows (1, k+1, *) -> action (1, 8)

Each ONNX file also carries the common metadata in its ``metadata_props`` (key
``civil.meta``) and its role (``civil.role``). :func:`open_model_dir` checks all of it
(files present and unaltered, metadata consistent, graph inputs and outputs as declared)
before anything moves; the runtime never opens a pickle or a ``.pt``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from civil.common.digest import sha256_file

MODEL_FORMAT = 1
# The policy rates the runtime runs (Hz): below, one action would drive the arm for more
# than half a second and stale frames would go unnoticed as long; above, a tick would
# leave the command stream (250 Hz) too few cycles to follow it.
MIN_POLICY_RATE_HZ = 2.0
MAX_POLICY_RATE_HZ = 50.0
META_FILE = "civil_model.json"
ROLES = ("static_encoder", "ego_encoder", "policy")
_DTYPES = {"uint8": np.uint8, "float32": np.float32}
_ORT_TYPES = {"tensor(uint8)": "uint8", "tensor(float)": "float32"}


class ModelDirError(ValueError):
    """A model directory that must not be run: missing files, tampering, mismatches."""


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: str  # "uint8" or "float32"

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TensorSpec:
        return cls(
            name=str(d["name"]), shape=tuple(int(x) for x in d["shape"]), dtype=str(d["dtype"])
        )

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class GraphSpec:
    file: str
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> GraphSpec:
        return cls(
            file=str(d["file"]),
            sha256=str(d["sha256"]),
            inputs=tuple(TensorSpec.from_json(x) for x in d["inputs"]),
            outputs=tuple(TensorSpec.from_json(x) for x in d["outputs"]),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "sha256": self.sha256,
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
        }


@dataclass(frozen=True)
class CameraMeta:
    width: int
    height: int
    K: tuple[tuple[float, ...], ...]  # 3x3 intrinsics (px) of the camera the model was trained on
    world_from_camera: tuple[tuple[float, ...], ...] | None  # 4x4, None for a moving camera


@dataclass(frozen=True)
class ModelMeta:
    """What the runtime needs to know about an exported model (the ``common`` part is also
    stored inside every ONNX file)."""

    common: dict[str, Any]
    graphs: dict[str, GraphSpec]

    @property
    def policy_rate_hz(self) -> float:
        return float(self.common["policy_rate_hz"])

    @property
    def history(self) -> int:
        return int(self.common["history"])

    @property
    def window(self) -> int:
        return self.history + 1

    @property
    def method(self) -> str:
        return str(self.common["method"])

    @property
    def marker_dim(self) -> int:
        return int(self.common["marker_dim"])

    @property
    def marked(self) -> tuple[str, ...]:
        return tuple(self.common["marked"])

    @property
    def task(self) -> str:
        return str(self.common["task"])

    def camera(self, name: str) -> CameraMeta:
        c = self.common["cameras"][name]
        pose = c.get("world_from_camera")
        return CameraMeta(
            width=int(c["width"]),
            height=int(c["height"]),
            K=tuple(tuple(float(v) for v in row) for row in c["K"]),
            world_from_camera=None
            if pose is None
            else tuple(tuple(float(v) for v in row) for row in pose),
        )

    def to_json(self) -> dict[str, Any]:
        return {"common": self.common, "graphs": {k: g.to_json() for k, g in self.graphs.items()}}


def canonical(common: dict[str, Any]) -> str:
    """The exact string stored as ``civil.meta`` in every ONNX file."""
    return json.dumps(common, sort_keys=True, separators=(",", ":"))


def read_meta(directory: Path) -> ModelMeta:
    directory = Path(directory)
    path = directory / META_FILE
    if not directory.is_dir():
        raise ModelDirError(f"{directory}: no such model directory")
    if not path.is_file():
        raise ModelDirError(f"{directory}: {META_FILE} is missing")
    try:
        doc = json.loads(path.read_text())
        common = doc["common"]
        if int(common.get("format_version", -1)) != MODEL_FORMAT:
            raise ModelDirError(
                f"{path}: model format {common.get('format_version')!r}, this runtime reads {MODEL_FORMAT}"
            )
        graphs = {role: GraphSpec.from_json(doc["graphs"][role]) for role in ROLES}
        for key in ("policy_rate_hz", "history", "cameras", "marker_dim", "method", "task"):
            if key not in common:
                raise ModelDirError(f"{path}: metadata lacks {key!r}")
        rate = common["policy_rate_hz"]
        if not (
            isinstance(rate, int | float)
            and not isinstance(rate, bool)
            and MIN_POLICY_RATE_HZ <= rate <= MAX_POLICY_RATE_HZ
        ):
            raise ModelDirError(
                f"{path}: policy_rate_hz must be a number from {MIN_POLICY_RATE_HZ:g} to "
                f"{MAX_POLICY_RATE_HZ:g} Hz, got {rate!r}"
            )
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelDirError(f"{path}: not valid JSON ({exc})") from None
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ModelDirError):
            raise
        raise ModelDirError(f"{path}: malformed metadata ({type(exc).__name__}: {exc})") from None
    return ModelMeta(common=common, graphs=graphs)


def verify(directory: Path, threads: int = 1) -> tuple[ModelMeta, dict[str, Any]]:
    """Check a model directory and open an onnxruntime session per role.

    Raises :class:`ModelDirError` naming the first problem: a missing or altered file,
    embedded metadata that differs from the JSON, inputs or outputs not as declared.
    """
    meta = read_meta(directory)
    expected = canonical(meta.common)
    sessions: dict[str, Any] = {}
    for role, spec in meta.graphs.items():
        path = Path(directory) / spec.file
        if not path.is_file():
            raise ModelDirError(f"{path}: missing ({role})")
        if sha256_file(path) != spec.sha256:
            raise ModelDirError(
                f"{path}: contents differ from the SHA-256 in {META_FILE} (altered or corrupt)"
            )
        sess = _session(path, spec, threads)
        props = sess.get_modelmeta().custom_metadata_map
        if props.get("civil.role") != role:
            raise ModelDirError(
                f"{path}: civil.role is {props.get('civil.role')!r}, expected {role!r}"
            )
        if props.get("civil.meta") != expected:
            raise ModelDirError(f"{path}: its embedded metadata does not match {META_FILE}")
        sessions[role] = sess
    return meta, sessions


def _session(path: Path, spec: GraphSpec, threads: int) -> Any:
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(
            str(path), sess_options=opts, providers=["CPUExecutionProvider"]
        )
    except Exception as exc:
        raise ModelDirError(
            f"{path}: onnxruntime cannot load it ({str(exc).splitlines()[0][:200]})"
        ) from None
    for kind, declared, actual in (
        ("input", spec.inputs, sess.get_inputs()),
        ("output", spec.outputs, sess.get_outputs()),
    ):
        got = [(a.name, tuple(a.shape), _ORT_TYPES.get(a.type, a.type)) for a in actual]
        want = [(t.name, t.shape, t.dtype) for t in declared]
        if got != want:
            raise ModelDirError(f"{path}: graph {kind}s {got} differ from the declared {want}")
    return sess


def zero_inputs(spec: GraphSpec) -> dict[str, np.ndarray]:
    return {t.name: np.zeros(t.shape, dtype=_DTYPES[t.dtype]) for t in spec.inputs}
