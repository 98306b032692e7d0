"""The contract between training and the robot: a directory of ONNX files and their metadata.

    <dir>/civil_model.json      everything below, plus each file's SHA-256
    <dir>/static_encoder.onnx   uint8 (1, H, W, 3) static image -> explicit, implicit, markers
    <dir>/ego_encoder.onnx      uint8 (1, h, w, 3) hand image   -> ego
    <dir>/policy.onnx           state, explicit, static, ego windows (1, k+1, *) -> action (1, 8)

A graph with ONNX external data lists each of its files under ``external_data`` (file name
-> SHA-256); every file name is a plain name inside the directory. Each ONNX file also carries the common metadata in its ``metadata_props`` (key
``civil.meta``) and its role (``civil.role``). :func:`open_model_dir` checks all of it
(files present and unaltered, metadata consistent, graph inputs and outputs as declared)
before anything moves; the runtime never opens a pickle or a ``.pt``.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

MODEL_FORMAT = 1
# The policy rates the runtime runs (Hz): below, one action would drive the arm for more
# than half a second and stale frames would go unnoticed as long; above, a tick would
# leave the command stream (250 Hz) too few cycles to follow it.
MIN_POLICY_RATE_HZ = 2.0
MAX_POLICY_RATE_HZ = 50.0
META_FILE = "civil_model.json"
ROLES = ("static_encoder", "ego_encoder", "policy")
CAMERAS = ("static", "ego")  # the cameras the model sees; their streams are named so
PRECISIONS = ("float32", "int8-static")  # of the encoders (the policy graph is float32)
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
    # ONNX external-data files the graph reads (plain names in the directory) -> SHA-256
    external_data: tuple[tuple[str, str], ...] = ()

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> GraphSpec:
        external = d.get("external_data", {})
        if not isinstance(external, dict):
            raise TypeError("external_data must map file names to SHA-256 digests")
        return cls(
            file=str(d["file"]),
            sha256=str(d["sha256"]),
            inputs=tuple(TensorSpec.from_json(x) for x in d["inputs"]),
            outputs=tuple(TensorSpec.from_json(x) for x in d["outputs"]),
            external_data=tuple((str(k), str(v)) for k, v in sorted(external.items())),
        )

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "file": self.file,
            "sha256": self.sha256,
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
        }
        if self.external_data:
            out["external_data"] = dict(self.external_data)
        return out


@dataclass(frozen=True)
class CameraMeta:
    width: int
    height: int
    K: tuple[tuple[float, ...], ...]  # 3x3 intrinsics (px) of the camera the model was trained on
    world_from_camera: tuple[tuple[float, ...], ...] | None  # 4x4, None for a moving camera
    # 4x4 pose in the hand's frame of a camera fixed to the hand; None where the model's
    # metadata does not say (a fixed camera, or a model exported before the field).
    hand_from_camera: tuple[tuple[float, ...], ...] | None = None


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

    @property
    def precision(self) -> str:
        """The encoders' precision: "float32" or "int8-static" (calibrated on data, see
        ``calibration``); exports before the field have ``int8_encoders``."""
        if "precision" in self.common:
            return str(self.common["precision"])
        return "int8-uncalibrated" if self.common.get("int8_encoders") else "float32"

    @property
    def calibration(self) -> dict[str, Any] | None:
        """For int8: the calibration data's file name, SHA-256 and frame counts."""
        return self.common.get("calibration")

    def describe(self) -> str:
        """One line naming the model and its variant, for logs and summaries."""
        c = self.calibration
        where = (
            f" calibrated on {c.get('frames')} frames of {c.get('dataset')} "
            f"(sha256 {str(c.get('dataset_sha256'))[:12]})"
            if isinstance(c, dict)
            else ""
        )
        return (
            f"{self.method} {self.common.get('encoder', '?')} ({self.task}, "
            f"{self.policy_rate_hz:g} Hz): {self.precision} encoders{where}"
        )

    def camera(self, name: str) -> CameraMeta:
        c = self.common["cameras"][name]

        def matrix(key: str) -> tuple[tuple[float, ...], ...] | None:
            m = c.get(key)
            return None if m is None else tuple(tuple(float(v) for v in row) for row in m)

        return CameraMeta(
            width=int(c["width"]),
            height=int(c["height"]),
            K=matrix("K"),
            world_from_camera=matrix("world_from_camera"),
            hand_from_camera=matrix("hand_from_camera"),
        )

    def to_json(self) -> dict[str, Any]:
        return {"common": self.common, "graphs": {k: g.to_json() for k, g in self.graphs.items()}}


_OPT_LEVELS = ("disabled", "basic", "extended", "all")
_EXECUTION_MODES = ("sequential", "parallel")


@dataclass(frozen=True)
class SessionSettings:
    """onnxruntime's settings for every session of a model (bench/bench_export.py measures
    them). ``intra_op_threads`` 1 leaves the other core of a 2-core computer to the
    controller and cameras, and lets the two encoders run at once, one per core."""

    intra_op_threads: int = 1
    graph_optimization: str = "all"  # one of _OPT_LEVELS
    mem_arena: bool = True  # onnxruntime's CPU memory arena
    execution_mode: str = "sequential"  # inter-op parallelism: "parallel" for independent branches

    def __post_init__(self) -> None:
        if not _int(self.intra_op_threads, 1, 256):
            raise ValueError(f"intra_op_threads must be 1 to 256, got {self.intra_op_threads!r}")
        if self.graph_optimization not in _OPT_LEVELS:
            raise ValueError(
                f"graph_optimization must be one of {_OPT_LEVELS}, got {self.graph_optimization!r}"
            )
        if self.execution_mode not in _EXECUTION_MODES:
            raise ValueError(
                f"execution_mode must be one of {_EXECUTION_MODES}, got {self.execution_mode!r}"
            )

    def options(self) -> Any:
        """An ``onnxruntime.SessionOptions`` with these settings."""
        import onnxruntime as ort  # noqa: PLC0415

        levels = {
            "disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.intra_op_threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = levels[self.graph_optimization]
        opts.enable_cpu_mem_arena = self.mem_arena
        opts.execution_mode = (
            ort.ExecutionMode.ORT_PARALLEL
            if self.execution_mode == "parallel"
            else ort.ExecutionMode.ORT_SEQUENTIAL
        )
        opts.log_severity_level = 3
        return opts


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
        meta = ModelMeta(common=common, graphs=graphs)
        _validate(meta, path)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelDirError(f"{path}: not valid JSON ({exc})") from None
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, ModelDirError):
            raise
        raise ModelDirError(f"{path}: malformed metadata ({type(exc).__name__}: {exc})") from None
    return meta


MAX_HISTORY = 16
MAX_IMAGE_SIDE = 4096
_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _int(value: Any, lo: int, hi: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def _matrix(value: Any, n: int) -> bool:
    return (
        isinstance(value, list)
        and len(value) == n
        and all(
            isinstance(row, list)
            and len(row) == n
            and all(isinstance(v, int | float) and math.isfinite(v) for v in row)
            for row in value
        )
    )


def _validate(meta: ModelMeta, path: Path) -> None:
    """Every field the runtime uses, checked before anything starts."""
    c = meta.common

    def bad(what: str) -> ModelDirError:
        return ModelDirError(f"{path}: {what}")

    if not _int(c["history"], 0, MAX_HISTORY):
        raise bad(f"history must be an integer from 0 to {MAX_HISTORY}, got {c['history']!r}")
    if not (_int(c["marker_dim"], 0, 6 * 64) and c["marker_dim"] % 6 == 0):
        raise bad(f"marker_dim must be a multiple of 6, got {c['marker_dim']!r}")
    for key in ("method", "task"):
        if not (isinstance(c[key], str) and c[key]):
            raise bad(f"{key} must be a non-empty string, got {c[key]!r}")
    if c.get("precision", "float32") not in PRECISIONS:
        raise bad(f"precision must be one of {list(PRECISIONS)}, got {c.get('precision')!r}")
    cal = c.get("calibration")
    if c.get("precision") == "int8-static" and not (
        isinstance(cal, dict)
        and _SHA256.match(str(cal.get("dataset_sha256", "")))
        and _int(cal.get("frames"), 1, 10**7)
    ):
        raise bad("an int8-static model needs its calibration's dataset_sha256 and frames")
    marked = c.get("marked", [])
    if not (isinstance(marked, list) and all(isinstance(m, str) for m in marked)):
        raise bad(f"marked must be a list of object names, got {marked!r}")
    _validate_cameras(meta, bad)
    _validate_graphs(meta, bad)


def _validate_cameras(meta: ModelMeta, bad: Any) -> None:
    cams = meta.common["cameras"]
    if not (isinstance(cams, dict) and set(cams) == set(CAMERAS)):
        got = sorted(cams) if isinstance(cams, dict) else cams
        raise bad(f"cameras must be exactly {list(CAMERAS)}, got {got!r}")
    for name in CAMERAS:
        cam = cams[name]
        if not isinstance(cam, dict):
            raise bad(f"camera {name!r} must be an object")
        for side in ("width", "height"):
            if not _int(cam.get(side), 1, MAX_IMAGE_SIDE):
                raise bad(
                    f"camera {name!r} {side} must be an integer from 1 to {MAX_IMAGE_SIDE}, "
                    f"got {cam.get(side)!r}"
                )
        if not _matrix(cam.get("K"), 3):
            raise bad(f"camera {name!r} K must be a 3x3 matrix of finite numbers")
        for key in ("world_from_camera", "hand_from_camera"):
            pose = cam.get(key)
            if pose is not None and not _matrix(pose, 4):
                raise bad(f"camera {name!r} {key} must be null or a 4x4 matrix")
        image = meta.graphs[f"{name}_encoder"].inputs
        want = (1, cam["height"], cam["width"], 3)
        if len(image) != 1 or image[0].shape != want or image[0].dtype != "uint8":
            raise bad(f"{name}_encoder's input must be uint8 {want}, got {image}")


def _validate_graphs(meta: ModelMeta, bad: Any) -> None:
    for role, spec in meta.graphs.items():
        for file, digest in ((spec.file, spec.sha256), *spec.external_data):
            _plain_name(file, f"{role} file", bad)
            if not _SHA256.match(digest):
                raise bad(f"{role}: {file!r} has no SHA-256 (64 hex digits), got {digest!r}")
        for t in spec.inputs + spec.outputs:
            if t.dtype not in _DTYPES or not all(d >= 1 for d in t.shape):
                raise bad(f"{role}: tensor {t.name!r} has dtype {t.dtype!r}, shape {t.shape}")
    window = meta.common["history"] + 1
    for t in meta.graphs["policy"].inputs:
        if len(t.shape) != 3 or t.shape[:2] != (1, window):
            raise bad(f"policy input {t.name!r} is {t.shape}, the history needs (1, {window}, n)")


def _plain_name(name: str, what: str, bad: Any) -> None:
    """A file of the model is a plain name in its directory: no path, no '..'."""
    if (
        not name
        or name in (".", "..")
        or "/" in name
        or "\\" in name
        or "\0" in name
        or Path(name).name != name
    ):
        raise bad(f"{what} {name!r} must be a plain file name in the directory")


def _read_inside(directory: Path, name: str, role: str) -> bytes:
    """The bytes of a model file, refusing one that leads outside the directory (a link)."""
    path = directory / name
    if not path.is_file():
        raise ModelDirError(f"{path}: missing ({role})")
    if path.resolve().parent != directory.resolve():
        raise ModelDirError(f"{path}: leads outside the model directory ({role})")
    return path.read_bytes()


def verify(
    directory: Path, settings: SessionSettings | int = 1
) -> tuple[ModelMeta, dict[str, Any]]:
    """Check a model directory and open an onnxruntime session per role (``settings``, or
    an intra-op thread count with the other settings' defaults).

    Raises :class:`ModelDirError` naming the first problem: a missing or altered file,
    embedded metadata that differs from the JSON, inputs or outputs not as declared.
    """
    meta = read_meta(directory)
    expected = canonical(meta.common)
    sessions: dict[str, Any] = {}
    directory = Path(directory)
    for role, spec in meta.graphs.items():
        path = directory / spec.file
        # Every byte onnxruntime reads is a byte hashed here: the graph goes to it from
        # memory, its external data from a private folder holding only the hashed files.
        with tempfile.TemporaryDirectory(prefix="civil-model-") as private:
            blobs = {}
            for name, digest in ((spec.file, spec.sha256), *spec.external_data):
                blob = _read_inside(directory, name, role)
                if hashlib.sha256(blob).hexdigest() != digest:
                    raise ModelDirError(
                        f"{directory / name}: contents differ from the SHA-256 in {META_FILE} "
                        "(altered or corrupt)"
                    )
                blobs[name] = blob
            for name, _ in spec.external_data:
                (Path(private) / name).write_bytes(blobs[name])
            sess = _session(path, blobs[spec.file], Path(private), spec, settings)
        props = sess.get_modelmeta().custom_metadata_map
        if props.get("civil.role") != role:
            raise ModelDirError(
                f"{path}: civil.role is {props.get('civil.role')!r}, expected {role!r}"
            )
        if props.get("civil.meta") != expected:
            raise ModelDirError(f"{path}: its embedded metadata does not match {META_FILE}")
        sessions[role] = sess
    return meta, sessions


def _session(
    path: Path, model: bytes, external: Path, spec: GraphSpec, settings: SessionSettings | int
) -> Any:
    import onnxruntime as ort  # noqa: PLC0415

    if not isinstance(settings, SessionSettings):
        settings = SessionSettings(intra_op_threads=settings)
    opts = settings.options()
    opts.add_session_config_entry(
        "session.model_external_initializers_file_folder_path", str(external)
    )
    try:
        sess = ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])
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
