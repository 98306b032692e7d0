"""Export a checkpoint to the ONNX files and metadata the runtime runs (see
``civil.runtime.model_dir`` for the contract), with parity checks against torch.

Three graphs, batch size 1, fixed shapes, opset 17:
- ``static_encoder.onnx``: uint8 (1, H, W, 3) -> explicit (1, d_b) [normalised, the
  policy's input], implicit (1, ds), markers (1, d_b) [phi_explicit in marker units: m and
  rad in the static camera frame, for display];
- ``ego_encoder.onnx``: uint8 (1, h, w, 3) -> ego (1, de);
- ``policy.onnx``: state (1, T, 8) rad and m, explicit (1, T, d_b), static (1, T, ds),
  ego (1, T, de) -> action (1, 8): 7 joint velocities rad/s and the gripper command.
Resizing, scaling, layout and normalisation are inside the graphs. The encoders are the
ones the robot runs: the causal encoders c_lambda for CIVIL and the implicit ablation,
f_psi for BC and the explicit ablation.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from civil.common.digest import sha256_file
from civil.export.quantise import (
    INT8_ACTION_TOLERANCE_RAD_S,
    PRECISION_FLOAT,
    PRECISION_INT8,
    CalibrationError,
    load_calibration,
    quantise_dir,
)
from civil.runtime import __version__
from civil.runtime.limits import FRANKA
from civil.runtime.model_dir import (
    META_FILE,
    MODEL_FORMAT,
    ROLES,
    GraphSpec,
    ModelDirError,
    ModelMeta,
    TensorSpec,
    canonical,
    verify,
)
from civil.trainer.checkpoint import Checkpoint, load_checkpoint
from civil.trainer.model import CivilModel, Encoders

log = logging.getLogger(__name__)

OPSET = 17
# Largest |onnxruntime - torch| allowed per output, float32 graphs. Both run float32
# kernels; differences come from operation order and fused kernels (measured ~1e-6).
PARITY_TOLERANCE = 1e-3
FILES = {role: f"{role}.onnx" for role in ROLES}


class ExportError(ValueError):
    """The export cannot be done or did not meet its checks; nothing was written."""


class StaticEncoderGraph(nn.Module):
    def __init__(self, model: CivilModel, encoders: Encoders) -> None:
        super().__init__()
        self.encoders = encoders
        self.register_buffer("marker_mean", model.marker_mean.clone())
        self.register_buffer("marker_std", model.marker_std.clone())

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        s = self.encoders.static(image)
        explicit = s[:, : self.encoders.marker_dim]
        return (
            explicit,
            s[:, self.encoders.marker_dim :],
            explicit * self.marker_std + self.marker_mean,
        )


class EgoEncoderGraph(nn.Module):
    def __init__(self, encoders: Encoders) -> None:
        super().__init__()
        self.encoders = encoders

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.encoders.ego(image)


class PolicyGraph(nn.Module):
    def __init__(self, model: CivilModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, state: torch.Tensor, explicit: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        return self.model.act(state, explicit, static, ego)


@dataclass
class ExportReport:
    out: Path
    parity_max_abs: dict[str, float] = field(default_factory=dict)
    int8: dict[str, float] = field(default_factory=dict)
    precision: str = PRECISION_FLOAT
    seconds: float = 0.0


def specs(ck: Checkpoint) -> dict[str, tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]]:
    cfg = ck.model.cfg
    cams = ck.meta["cameras"]
    t = cfg.window
    s, e = cams["static"], cams["ego"]
    return {
        "static_encoder": (
            (TensorSpec("image", (1, int(s["height"]), int(s["width"]), 3), "uint8"),),
            (
                TensorSpec("explicit", (1, cfg.marker_dim), "float32"),
                TensorSpec("implicit", (1, cfg.static_implicit_dim), "float32"),
                TensorSpec("markers", (1, cfg.marker_dim), "float32"),
            ),
        ),
        "ego_encoder": (
            (TensorSpec("image", (1, int(e["height"]), int(e["width"]), 3), "uint8"),),
            (TensorSpec("ego", (1, cfg.ego_dim), "float32"),),
        ),
        "policy": (
            (
                TensorSpec("state", (1, t, cfg.state_dim), "float32"),
                TensorSpec("explicit", (1, t, cfg.marker_dim), "float32"),
                TensorSpec("static", (1, t, cfg.static_implicit_dim), "float32"),
                TensorSpec("ego", (1, t, cfg.ego_dim), "float32"),
            ),
            (TensorSpec("action", (1, cfg.action_dim), "float32"),),
        ),
    }


def common_meta(
    ck: Checkpoint, precision: str = PRECISION_FLOAT, calibration: dict[str, Any] | None = None
) -> dict[str, Any]:
    m, cfg = ck.model, ck.model.cfg
    return {
        "format_version": MODEL_FORMAT,
        "civil_version": __version__,
        "method": ck.config.method,
        "preset": ck.config.preset,
        "encoder": cfg.encoder,
        "task": ck.meta["task"],
        "source_checkpoint_sha256": ck.sha256,
        "policy_rate_hz": float(ck.meta["frame_rate_hz"]),
        "history": cfg.history,
        "cameras": ck.meta["cameras"],
        "encoder_input_size": {"static": list(cfg.static_size), "ego": list(cfg.ego_size)},
        "marker_dim": cfg.marker_dim,
        "marked": ck.meta.get("marked", []),
        "relevant": ck.meta.get("relevant", []),
        "normalisation": {
            k: getattr(m, k).tolist()
            for k in (
                "state_mean",
                "state_std",
                "action_mean",
                "action_std",
                "marker_mean",
                "marker_std",
                "grasp_mean",
                "grasp_std",
                "twist_mean",
                "twist_std",
            )
        },
        "grasp_point": True,  # the model's structure (docs/decisions.md)
        "action_space": "cartesian",
        "relative_markers": True,
        "franka_limits": FRANKA.to_json(),
        "state_names": [f"q{i}" for i in range(1, 8)] + ["gripper_width"],
        "action_names": [f"dq{i}" for i in range(1, 8)] + ["gripper"],
        "precision": precision,  # of the encoders; the policy graph is always float32
        "calibration": calibration,  # int8: the data the ranges came from (quantise.py)
        "opset": OPSET,
        "parity_tolerance": PARITY_TOLERANCE,
    }


def _graphs(ck: Checkpoint) -> dict[str, nn.Module]:
    enc = ck.model.run_encoders()
    graphs = {
        "static_encoder": StaticEncoderGraph(ck.model, enc),
        "ego_encoder": EgoEncoderGraph(enc),
        "policy": PolicyGraph(ck.model),
    }
    for g in graphs.values():
        g.eval()
    return graphs


def _example(spec: tuple[TensorSpec, ...], rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    out = []
    for t in spec:
        if t.dtype == "uint8":
            out.append(rng.integers(0, 256, t.shape, dtype=np.uint8))
        else:
            out.append(rng.standard_normal(t.shape).astype(np.float32))
    return tuple(out)


def _torch_export(
    module: nn.Module,
    example: tuple[np.ndarray, ...],
    ins: tuple[TensorSpec, ...],
    outs: tuple[TensorSpec, ...],
    path: Path,
) -> None:
    args = tuple(torch.from_numpy(a) for a in example)
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=[t.name for t in ins],
            output_names=[t.name for t in outs],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )


def _optimise_offline(path: Path) -> None:
    """Apply onnxruntime's portable (basic) graph optimisations once, at export time."""
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    optimised = path.with_suffix(".opt.onnx")
    opts.optimized_model_filepath = str(optimised)
    opts.log_severity_level = 3
    ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    optimised.replace(path)


def _stamp(path: Path, role: str, common: dict[str, Any]) -> None:
    import onnx  # noqa: PLC0415

    model = onnx.load(str(path))
    del model.metadata_props[:]
    for key, value in (("civil.role", role), ("civil.meta", canonical(common))):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    model.producer_name = "civil-export"
    model.producer_version = __version__
    onnx.checker.check_model(model, full_check=True)
    onnx.save(model, str(path))


def _parity_inputs(
    ck: Checkpoint, sp: dict, n: int, rng: np.random.Generator
) -> dict[str, list[tuple[np.ndarray, ...]]]:
    """Encoder inputs from the checkpoint's dataset when it is at hand, else random."""
    static_frames: list[np.ndarray] = []
    ego_frames: list[np.ndarray] = []
    data = Path(str(ck.meta.get("dataset", "")))
    if data.is_file():
        try:
            from civil.dataset.format import Dataset  # noqa: PLC0415

            with Dataset(data) as ds:
                for name in ds.names()[:n]:
                    g = ds.group(name)
                    t = int(g.attrs["num_samples"]) // 2
                    static_frames.append(g["obs/static_image"][t : t + 1])
                    ego_frames.append(g["obs/ego_image"][t : t + 1])
        except Exception as exc:
            log.info("parity on random inputs: %s", exc)
            static_frames, ego_frames = [], []
    while len(static_frames) < n:
        static_frames.append(_example(sp["static_encoder"][0], rng)[0])
        ego_frames.append(_example(sp["ego_encoder"][0], rng)[0])
    return {
        "static_encoder": [(f,) for f in static_frames],
        "ego_encoder": [(f,) for f in ego_frames],
        "policy": [_example(sp["policy"][0], rng) for _ in range(n)],
    }


def _ort(path: Path) -> Any:
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def check_meta(ck: Checkpoint, checkpoint: Path) -> None:
    """The checkpoint's metadata holds what the export writes (task, frame rate, both
    cameras' sizes), or ``ExportError`` names the first field that does not."""
    from civil.dataset.format import CameraInfo  # noqa: PLC0415

    meta = ck.meta if isinstance(ck.meta, dict) else {}
    where = f"{checkpoint}: metadata"
    if not isinstance(meta.get("task"), str) or not meta["task"]:
        raise ExportError(f"{where} has no task (a checkpoint written by civil-train has)")
    rate = meta.get("frame_rate_hz")
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < rate < math.inf:
        raise ExportError(f"{where}: frame_rate_hz must be a positive number of Hz, got {rate!r}")
    cameras = meta.get("cameras")
    for cam in ("static", "ego"):
        info = cameras.get(cam) if isinstance(cameras, dict) else None
        try:
            CameraInfo(**info)
        except (TypeError, ValueError) as exc:
            detail = "missing" if info is None else str(exc).splitlines()[0]
            raise ExportError(f"{where}: camera {cam!r} {detail}") from None


def _parity(
    module: nn.Module, path: Path, ins: tuple[TensorSpec, ...], inputs: list[tuple[np.ndarray, ...]]
) -> dict[str, float]:
    sess = _ort(path)
    names = [o.name for o in sess.get_outputs()]
    worst = dict.fromkeys(names, 0.0)
    for example in inputs:
        got = sess.run(None, {t.name: a for t, a in zip(ins, example, strict=True)})
        with torch.no_grad():
            want = module(*(torch.from_numpy(a) for a in example))
        want = want if isinstance(want, tuple) else (want,)
        for name, g, w in zip(names, got, want, strict=True):
            both = np.concatenate([np.ravel(g), np.ravel(w.numpy())])
            err = float(np.max(np.abs(g - w.numpy()))) if np.all(np.isfinite(both)) else math.nan
            if not err <= worst[name]:  # NaN too, which max() would drop
                worst[name] = err
    return worst


def _prepare_out(out: Path) -> None:
    if out.exists():
        if not out.is_dir():
            raise ExportError(f"{out} exists and is not a directory")
        content = {p.name for p in out.iterdir()}
        ours = {META_FILE, *FILES.values()}
        if content and not content <= ours:
            raise ExportError(
                f"{out} exists with other content ({sorted(content - ours)[:3]}); choose another --out"
            )


def _calibration_source(ck: Checkpoint, calibrate: Path | None) -> Path:
    if calibrate is not None:
        return Path(calibrate)
    data = Path(str(ck.meta.get("dataset", "")))
    if not data.is_file():
        raise ExportError(
            "int8 needs calibration frames: give --calibrate DATA.hdf5 (the checkpoint's "
            f"own dataset {str(data)!r} is not at hand)"
        )
    return data


@contextlib.contextmanager
def _staged(out: Path, what: str) -> Iterator[Path]:
    """A temporary directory beside ``out`` to write a model directory into; swapped in
    for ``out`` when the block ends, removed (``out`` untouched) when it raises. A failed
    self-check or calibration becomes an :class:`ExportError` naming ``what``."""
    tmp = _temp_dir(out)
    try:
        yield tmp
        _swap_in(tmp, out)
    except ModelDirError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(f"{what} failed its own check: {exc}") from None
    except CalibrationError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ExportError(str(exc)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _temp_dir(out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    # mkdtemp makes the directory 0700; the model directory is read by other users (the
    # robot's service account), so it gets what mkdir would give it under the umask.
    umask = os.umask(0o022)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    return tmp


def _write_meta(tmp: Path, common: dict[str, Any], sp: dict, report: dict[str, Any]) -> None:
    """Stamp every graph with ``common``, write the JSON with their hashes, check it all."""
    graphs_json = {}
    for role in ROLES:
        path = tmp / FILES[role]
        _stamp(path, role, common)
        ins, outs = sp[role]
        graphs_json[role] = GraphSpec(FILES[role], sha256_file(path), ins, outs).to_json()
    doc = {"common": common, "graphs": graphs_json, "report": report}
    (tmp / META_FILE).write_text(json.dumps(doc, indent=1))
    verify(tmp)  # the runtime's own check, before the directory appears


def export(
    checkpoint: Path,
    out: Path,
    int8: bool = False,
    calibrate: Path | None = None,
    parity_examples: int = 4,
    seed: int = 0,
) -> ExportReport:
    """Write the model directory ``out`` from ``checkpoint``; atomic: on any failure
    nothing is left behind, and a previous export in ``out`` stays as it was. With
    ``int8`` the encoders are quantised, calibrated on ``calibrate`` (a civil dataset;
    default: the checkpoint's own), and must pass the int8 parity check (quantise.py)."""
    t0 = time.perf_counter()
    checkpoint, out = Path(checkpoint), Path(out)
    _prepare_out(out)
    ck = load_checkpoint(checkpoint)
    check_meta(ck, checkpoint)
    data = _calibration_source(ck, calibrate) if int8 else None
    rng = np.random.default_rng(seed)
    sp = specs(ck)
    graphs = _graphs(ck)
    report = ExportReport(out=out)
    with _staged(out, "the exported directory") as tmp:
        parity_inputs = _parity_inputs(ck, sp, parity_examples, rng)
        for role, module in graphs.items():
            ins, outs = sp[role]
            path = tmp / FILES[role]
            _torch_export(module, _example(ins, rng), ins, outs, path)
            _optimise_offline(path)
            worst = _parity(module, path, ins, parity_inputs[role])
            for name, err in worst.items():
                report.parity_max_abs[f"{role}.{name}"] = err
                if math.isnan(err):
                    raise ExportError(
                        f"parity check failed: {role} output {name} is not finite (NaN or inf) "
                        "in torch or onnxruntime on the parity inputs; nothing exported"
                    )
                if not err <= PARITY_TOLERANCE:
                    raise ExportError(
                        f"parity check failed: {role} output {name} differs from torch by {err:.3g} (> {PARITY_TOLERANCE})"
                    )
        calibration = None
        if data is not None:
            cams = ck.meta["cameras"]
            calib = load_calibration(data, _camera(cams["static"]), _camera(cams["ego"]))
            calibration, report.int8 = quantise_dir(tmp, calib, ck.model.cfg.window)
            report.precision = PRECISION_INT8
        common = common_meta(ck, report.precision, calibration)
        _write_meta(
            tmp,
            common,
            sp,
            {
                "parity_max_abs": report.parity_max_abs,
                "int8": report.int8,
                "source_checkpoint": str(checkpoint),
            },
        )
    report.seconds = time.perf_counter() - t0
    return report


def _swap_in(tmp: Path, out: Path) -> None:
    if out.exists():
        old = out.with_name(f".{out.name}.old-{time.time_ns()}")
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)


def _camera(info: dict[str, Any]) -> Any:
    from civil.runtime.model_dir import CameraMeta  # noqa: PLC0415

    return CameraMeta(int(info["width"]), int(info["height"]), info["K"], None)


def quantise_model_dir(
    source: Path, out: Path, calibrate: Path, tolerance: float = INT8_ACTION_TOLERANCE_RAD_S
) -> ExportReport:
    """An int8 model directory ``out`` from a float32 one (no checkpoint needed: the
    shipped model's is not kept). The policy and its metadata are kept; the encoders are
    quantised and calibrated on ``calibrate``; atomic like :func:`export`."""
    t0 = time.perf_counter()
    source, out = Path(source), Path(out)
    if source.resolve() == out.resolve():
        raise ExportError(f"{out}: write the int8 model beside its float32 source, not over it")
    _prepare_out(out)
    try:
        meta: ModelMeta = verify(source)[0]
    except ModelDirError as exc:
        raise ExportError(f"source model refused: {exc}") from None
    if meta.precision != PRECISION_FLOAT:
        raise ExportError(f"{source}: its encoders are {meta.precision}; quantise a float32 model")
    report = ExportReport(out=out, precision=PRECISION_INT8)
    with _staged(out, "the int8 directory") as tmp:
        for role, spec in meta.graphs.items():
            if spec.external_data:
                raise ExportError(f"{source}: graphs with external data are not quantised here")
            shutil.copyfile(source / spec.file, tmp / FILES[role])
        calib = load_calibration(calibrate, meta.camera("static"), meta.camera("ego"))
        calibration, report.int8 = quantise_dir(tmp, calib, meta.window, tolerance)
        common = {**meta.common, "precision": PRECISION_INT8, "calibration": calibration}
        common.pop("int8_encoders", None)  # format 1's boolean, replaced by precision
        sp = {r: (g.inputs, g.outputs) for r, g in meta.graphs.items()}
        _write_meta(
            tmp,
            common,
            sp,
            {
                "int8": report.int8,
                "float_source": str(source),
                "float_source_sha256": {r: g.sha256 for r, g in meta.graphs.items()},
            },
        )
    report.seconds = time.perf_counter() - t0
    return report
