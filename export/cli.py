"""``civil-export``: a checkpoint -> the ONNX files and metadata the robot runs.

civil-export model.pt [--out DIR] [--int8 [--calibrate DATA.hdf5]]
civil-export FLOAT_MODEL_DIR --int8 --calibrate DATA.hdf5 --out DIR
civil-export --check DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from civil.runtime.model_dir import GraphSpec, TensorSpec


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="civil-export",
        description="Export a civil checkpoint to ONNX, or check an exported directory.",
    )
    p.add_argument(
        "checkpoint",
        type=Path,
        nargs="?",
        help="model.pt written by civil-train, or (with --int8) a float32 model directory",
    )
    p.add_argument(
        "--out", type=Path, help="output directory (default: the checkpoint's name without .pt)"
    )
    p.add_argument(
        "--int8",
        action="store_true",
        help="int8 static quantisation of the encoders (QDQ, per-channel weights), calibrated "
        "on a dataset's frames and checked on held-out ones; the policy stays float32",
    )
    p.add_argument(
        "--calibrate",
        type=Path,
        metavar="DATA",
        help="the civil dataset (HDF5) to calibrate on (default: the checkpoint's own)",
    )
    p.add_argument(
        "--check", type=Path, metavar="DIR", help="re-validate an exported directory instead"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    from civil.runtime.model_dir import ModelDirError, verify, zero_inputs  # noqa: PLC0415

    if args.check is not None:
        try:
            meta, sessions = verify(args.check)
            for role, sess in sessions.items():
                for what, inputs in (
                    ("zero", zero_inputs(meta.graphs[role])),
                    ("random", _random_inputs(meta.graphs[role])),
                ):
                    outputs = sess.run(None, inputs)
                    for spec, value in zip(meta.graphs[role].outputs, outputs, strict=True):
                        _check_output(role, spec, value, what)
        except ModelDirError as exc:
            print(f"civil-export: {exc}", file=sys.stderr)
            return 1
        print(
            f"{args.check}: ok ({meta.method}, {meta.task}, {meta.policy_rate_hz:g} Hz, history {meta.history}, {meta.precision})"
        )
        return 0
    if args.checkpoint is None:
        p.error("give a checkpoint to export, or --check DIR")
    return _export(p, args)


def _export(p: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.calibrate is not None and not args.int8:
        p.error("--calibrate goes with --int8")
    from civil.export.onnx_export import ExportError, export, quantise_model_dir  # noqa: PLC0415
    from civil.trainer.checkpoint import CheckpointError  # noqa: PLC0415

    from_dir = args.checkpoint.is_dir()
    if from_dir and not (args.int8 and args.calibrate and args.out):
        p.error("a model directory is quantised: give --int8 --calibrate DATA --out DIR")
    out = args.out or args.checkpoint.with_suffix("")
    try:
        if from_dir:
            report = quantise_model_dir(args.checkpoint, out, args.calibrate)
        else:
            report = export(args.checkpoint, out, int8=args.int8, calibrate=args.calibrate)
    except (ExportError, CheckpointError, OSError) as exc:
        print(f"civil-export: {exc}", file=sys.stderr)
        return 2
    print(f"{out}: {report.precision} encoders, exported in {report.seconds:.1f} s")
    if report.parity_max_abs:
        worst = max(report.parity_max_abs.values())
        print(f"  parity max |onnxruntime - torch| = {worst:.2e}")
        for name, err in sorted(report.parity_max_abs.items()):
            print(f"  {name:<28} {err:.2e}")
    if report.int8:
        i = report.int8
        print(
            f"  int8 vs float32 on {i['held_out_frames']} held-out frames: action error max "
            f"{i['action_max_abs_error_rad_s']:.4f} rad/s, p99 {i['action_p99_abs_error_rad_s']:.4f}, "
            f"mean {i['action_mean_abs_error_rad_s']:.5f} (tolerance {i['tolerance_rad_s']:g})"
        )
        print(
            f"  static {i['static_encoder_float_ms']:.2f} -> {i['static_encoder_int8_ms']:.2f} ms "
            f"({i['static_encoder_speedup']:.2f}x), ego {i['ego_encoder_float_ms']:.2f} -> "
            f"{i['ego_encoder_int8_ms']:.2f} ms ({i['ego_encoder_speedup']:.2f}x)"
        )
    return 0


def _random_inputs(graph: GraphSpec) -> dict[str, np.ndarray]:
    """Seeded inputs of a graph: images of random pixels, standard normal features."""
    rng = np.random.default_rng(0)
    return {
        t.name: rng.integers(0, 256, t.shape, dtype=np.uint8)
        if t.dtype == "uint8"
        else rng.standard_normal(t.shape).astype(np.float32)
        for t in graph.inputs
    }


def _check_output(role: str, spec: TensorSpec, value: np.ndarray, inputs: str) -> None:
    from civil.runtime.model_dir import ModelDirError  # noqa: PLC0415

    if tuple(value.shape) != spec.shape:
        raise ModelDirError(
            f"{role}: output {spec.name} has shape {value.shape}, declared {spec.shape}"
        )
    if not np.all(np.isfinite(value)):
        raise ModelDirError(
            f"{role}: output {spec.name} is not finite (NaN or inf) on {inputs} inputs"
        )


if __name__ == "__main__":
    sys.exit(main())
