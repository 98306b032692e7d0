"""int8 static quantisation of the two encoders, calibrated on a dataset's own frames.

The policy graph stays float32. Calibration and parity use frames prepared exactly as the
runtime prepares camera frames (``civil.runtime.cameras.fit`` to the camera's size, uint8
HWC, batch 1), from different episodes: calibration on most episodes (demos and play),
parity on held-out demonstrations, whose states build the policy's windows the way
``PolicyRunner.push`` does. The error is the whole pipeline's (int8 encoders + float
policy against all float32), in the action's own units.

Only onnxruntime and numpy are needed: a float32 model directory (a checkpoint's export,
or a shipped model whose checkpoint is gone) is quantised from its ONNX files.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from civil.common.digest import sha256_file
from civil.runtime.cameras import fit
from civil.runtime.model_dir import CameraMeta

log = logging.getLogger(__name__)

ENCODERS = ("static_encoder", "ego_encoder")
PRECISION_FLOAT = "float32"
PRECISION_INT8 = "int8-static"
# Frames the calibration sees, spread evenly over the calibration episodes.
CALIBRATION_FRAMES = 300
# Frames of held-out demonstrations the parity is measured on (all of an episode's frames
# until this many, so that the policy's windows are real ones).
HELD_OUT_FRAMES = 120
# Every HELD_OUT_EVERY-th demonstration (at least one) is held out of the calibration.
HELD_OUT_EVERY = 5
# Largest |action_int8 - action_float32| allowed on the held-out frames, in rad/s, over
# the 7 joint velocities (the gripper command is reported, not checked). 0.2 rad/s held
# for one 0.1 s tick moves a joint 0.02 rad. Measured on the shipped pick model (120
# held-out frames): 0.109 max, 0.027 p99, 0.0026 mean; +-1 grey level of pixel noise on
# the float model alone gives 0.044 max; quantising the first convolution too, 1.16.
# A calibration on blank frames exceeds it (tests/export).
INT8_ACTION_TOLERANCE_RAD_S = 0.2
# Ops given int8 kernels. Normalisation, resizing and the spatial softmax stay float: they
# are cheap, and quantising the uint8 -> float preprocessing only loses precision. The
# first convolution (on the normalised image) stays float too: quantised, it moved the
# shipped pick model's actions by up to 1.16 rad/s on held-out frames (p99 0.24); float,
# by 0.066 (p99 0.013), where +-1 grey level of pixel noise moves them by 0.044.
QUANTISED_OPS = ("Conv", "Gemm", "MatMul")


class CalibrationError(ValueError):
    """The calibration data cannot be used, or the int8 model failed its parity check."""


@dataclass(frozen=True)
class HeldOutEpisode:
    name: str
    state: np.ndarray  # (T, 8) rad and m
    static: np.ndarray  # (T, H, W, 3) uint8, runtime-prepared
    ego: np.ndarray  # (T, h, w, 3) uint8, runtime-prepared


@dataclass(frozen=True)
class CalibrationData:
    path: Path
    sha256: str
    static: np.ndarray  # (N, H, W, 3) uint8
    ego: np.ndarray  # (N, h, w, 3) uint8
    held_out: tuple[HeldOutEpisode, ...]
    calibration_episodes: int

    @property
    def held_out_frames(self) -> int:
        return sum(len(e.state) for e in self.held_out)


def _prepare(frames: np.ndarray, cam: CameraMeta, where: str) -> np.ndarray:
    """Frames as the runtime feeds them to the encoder: uint8 (N, H, W, 3) at the camera's size."""
    if frames.dtype != np.uint8:
        arr = np.asarray(frames)
        bad = "NaN or inf" if not np.all(np.isfinite(arr)) else f"dtype {arr.dtype}"
        raise CalibrationError(
            f"{where}: camera frames must be uint8 images, these hold {bad}; "
            "a camera never delivers them, so they cannot calibrate the encoders"
        )
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise CalibrationError(f"{where}: camera frames of shape {frames.shape}, want (T, H, W, 3)")
    return np.stack([fit(f, cam.width, cam.height) for f in frames])


def load_calibration(
    data: Path,
    static_cam: CameraMeta,
    ego_cam: CameraMeta,
    frames: int = CALIBRATION_FRAMES,
    held_out_frames: int = HELD_OUT_FRAMES,
) -> CalibrationData:
    """Calibration frames and held-out episodes from a civil dataset (HDF5), split by episode."""
    from civil.dataset.format import Dataset, DatasetError  # noqa: PLC0415

    data = Path(data)
    try:
        ds = Dataset(data)
    except DatasetError as exc:
        raise CalibrationError(str(exc)) from None
    with ds:
        demos = ds.names()
        play = ds.names(play=True)
        if len(demos) < 2:
            raise CalibrationError(
                f"{data}: {len(demos)} demonstration(s); calibration needs at least 2 "
                "(one is held out for the parity check)"
            )
        held = [n for i, n in enumerate(demos) if i % HELD_OUT_EVERY == HELD_OUT_EVERY - 1]
        held = held or demos[-1:]
        calib = [(n, False) for n in demos if n not in held] + [(n, True) for n in play]
        lengths = [int(ds.group(n, p)["obs/state"].shape[0]) for n, p in calib]
        total = sum(lengths)
        # evenly spread indices over the concatenated calibration episodes
        picks = np.unique(np.linspace(0, total - 1, min(frames, total)).round().astype(int))
        starts = np.cumsum([0, *lengths])
        static_out, ego_out = [], []
        for (name, is_play), lo, hi in zip(calib, starts[:-1], starts[1:], strict=True):
            idx = picks[(picks >= lo) & (picks < hi)] - lo
            if len(idx) == 0:
                continue
            g = ds.group(name, is_play)
            where = f"{data}:{'play' if is_play else 'data'}/{name}"
            static_out.append(_prepare(g["obs/static_image"][np.sort(idx)], static_cam, where))
            ego_out.append(_prepare(g["obs/ego_image"][np.sort(idx)], ego_cam, where))
        held_out = []
        budget = held_out_frames
        for name in held:
            if budget <= 0:
                break
            g = ds.group(name)
            n = min(int(g["obs/state"].shape[0]), budget)
            where = f"{data}:data/{name}"
            held_out.append(
                HeldOutEpisode(
                    name=name,
                    state=np.asarray(g["obs/state"][:n], np.float32),
                    static=_prepare(g["obs/static_image"][:n], static_cam, where),
                    ego=_prepare(g["obs/ego_image"][:n], ego_cam, where),
                )
            )
            budget -= n
    return CalibrationData(
        path=data,
        sha256=sha256_file(data),
        static=np.concatenate(static_out),
        ego=np.concatenate(ego_out),
        held_out=tuple(held_out),
        calibration_episodes=len(calib),
    )


def _session(path: Path, threads: int = 1) -> Any:
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


@contextlib.contextmanager
def _quiet() -> Any:
    """onnxruntime's quantiser prints, warns and logs per tensor on the root logger."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        root.setLevel(level)


def _first_conv(path: Path) -> list[str]:
    import onnx  # noqa: PLC0415

    nodes = onnx.load(str(path)).graph.node  # topologically sorted
    return [next(n.name for n in nodes if n.op_type == "Conv")][:1]


def quantise_encoder(src: Path, dst: Path, frames: np.ndarray) -> None:
    """QDQ int8: per-channel symmetric int8 weights, uint8 activations, min-max ranges over
    ``frames`` (N, H, W, 3) uint8, each fed as batch 1 the way the runtime feeds it; the
    first convolution stays float32 (see ``QUANTISED_OPS``)."""
    from onnxruntime.quantization import (  # noqa: PLC0415
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process  # noqa: PLC0415

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self._i = 0

        def get_next(self) -> dict[str, np.ndarray] | None:
            if self._i >= len(frames):
                return None
            self._i += 1
            return {"image": frames[self._i - 1 : self._i]}

    pre = dst.with_suffix(".pre.onnx")
    try:
        with _quiet():
            quant_pre_process(str(src), str(pre))
            quantize_static(
                str(pre),
                str(dst),
                Reader(),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                op_types_to_quantize=list(QUANTISED_OPS),
                nodes_to_exclude=_first_conv(pre),
                calibrate_method=CalibrationMethod.MinMax,
                extra_options={"WeightSymmetric": True, "ActivationSymmetric": False},
            )
    finally:
        pre.unlink(missing_ok=True)
        # the calibrator's augmented model, left beside the source by some versions
        for p in src.parent.glob("augmented_model*.onnx"):
            p.unlink(missing_ok=True)


def _actions(sessions: dict[str, Any], episode: HeldOutEpisode, window: int) -> np.ndarray:
    """(T, 8) actions of one episode, windows built as ``PolicyRunner.push`` builds them."""
    feats = []
    for s, e in zip(episode.static, episode.ego, strict=True):
        ex, im, _ = sessions["static_encoder"].run(None, {"image": s[None]})
        (eg,) = sessions["ego_encoder"].run(None, {"image": e[None]})
        feats.append((ex[0], im[0], eg[0]))
    out = []
    for t in range(len(feats)):
        idx = [max(0, t - window + 1 + i) for i in range(window)]
        feeds = {
            "state": episode.state[idx][None],
            "explicit": np.stack([feats[i][0] for i in idx])[None],
            "static": np.stack([feats[i][1] for i in idx])[None],
            "ego": np.stack([feats[i][2] for i in idx])[None],
        }
        out.append(sessions["policy"].run(None, feeds)[0][0])
    return np.stack(out)


def _median_ms(sess: Any, frame: np.ndarray, n: int = 30) -> float:
    feeds = {"image": frame[None]}
    sess.run(None, feeds)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def quantise_dir(
    directory: Path,
    calib: CalibrationData,
    window: int,
    tolerance: float = INT8_ACTION_TOLERANCE_RAD_S,
) -> tuple[dict[str, Any], dict[str, float]]:
    """Replace the float32 encoders in ``directory`` (a model directory being written) by
    calibrated int8 ones. Returns the metadata's ``calibration`` entry and the report
    (action errors on the held-out frames, encoder latencies); raises
    :class:`CalibrationError` when the int8 pipeline's action error exceeds ``tolerance``
    or is not finite, leaving the float32 files in place."""
    floats = {r: _session(directory / f"{r}.onnx") for r in (*ENCODERS, "policy")}
    frames = {"static_encoder": calib.static, "ego_encoder": calib.ego}
    staged = {}
    for role in ENCODERS:
        dst = directory / f"{role}.int8.onnx"
        quantise_encoder(directory / f"{role}.onnx", dst, frames[role])
        staged[role] = dst
    ints = {r: _session(p) for r, p in staged.items()} | {"policy": floats["policy"]}
    want = np.concatenate([_actions(floats, ep, window) for ep in calib.held_out])
    got = np.concatenate([_actions(ints, ep, window) for ep in calib.held_out])
    err = np.abs(got - want)
    joints = err[:, :7]
    finite = bool(np.all(np.isfinite(got)))
    report = {
        "action_max_abs_error_rad_s": float(np.max(joints)) if finite else math.nan,
        "action_p99_abs_error_rad_s": float(np.percentile(joints, 99)) if finite else math.nan,
        "action_mean_abs_error_rad_s": float(np.mean(joints)) if finite else math.nan,
        "gripper_max_abs_error": float(np.max(err[:, 7])) if finite else math.nan,
        "float_action_max_abs_rad_s": float(np.max(np.abs(want[:, :7]))),
        "held_out_frames": len(want),
        "tolerance_rad_s": tolerance,
    }
    for role in ENCODERS:
        f = frames[role][0]
        report[f"{role}_float_ms"] = _median_ms(floats[role], f)
        report[f"{role}_int8_ms"] = _median_ms(ints[role], f)
        report[f"{role}_speedup"] = report[f"{role}_float_ms"] / report[f"{role}_int8_ms"]
    worst = report["action_max_abs_error_rad_s"]
    if not finite or not worst <= tolerance:
        for p in staged.values():
            p.unlink(missing_ok=True)
        what = "is not finite (NaN or inf)" if not finite else f"is {worst:.3g} rad/s"
        raise CalibrationError(
            f"int8 parity check failed: the action error against float32 on {len(want)} "
            f"held-out frames {what} (> {tolerance:g} rad/s); calibration data "
            f"{calib.path} is not representative; nothing exported"
        )
    for role, p in staged.items():
        p.replace(directory / f"{role}.onnx")
    entry = {
        "dataset": calib.path.name,
        "dataset_sha256": calib.sha256,
        "frames": len(calib.static),
        "episodes": calib.calibration_episodes,
        "held_out_frames": len(want),
        "held_out_episodes": [e.name for e in calib.held_out],
        "method": "minmax",
        "format": "QDQ",
        "weights": "int8 per-channel symmetric",
        "activations": "uint8 per-tensor",
        "ops": list(QUANTISED_OPS),
        "float_ops": "the first Conv, normalisation, resizing, softmax",
        "action_tolerance_rad_s": tolerance,
    }
    return entry, report
