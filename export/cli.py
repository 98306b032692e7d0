"""``civil-export``: a checkpoint -> the ONNX files and metadata the robot runs.

civil-export model.pt [--out DIR] [--int8]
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
    p.add_argument("checkpoint", type=Path, nargs="?", help="model.pt written by civil-train")
    p.add_argument(
        "--out", type=Path, help="output directory (default: the checkpoint's name without .pt)"
    )
    p.add_argument(
        "--int8", action="store_true", help="quantise the encoders to int8 with onnxruntime"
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
            f"{args.check}: ok ({meta.method}, {meta.task}, {meta.policy_rate_hz:g} Hz, history {meta.history})"
        )
        return 0
    if args.checkpoint is None:
        p.error("give a checkpoint to export, or --check DIR")
    from civil.export.onnx_export import ExportError, export  # noqa: PLC0415
    from civil.trainer.checkpoint import CheckpointError  # noqa: PLC0415

    out = args.out or args.checkpoint.with_suffix("")
    try:
        report = export(args.checkpoint, out, int8=args.int8)
    except (ExportError, CheckpointError, OSError) as exc:
        print(f"civil-export: {exc}", file=sys.stderr)
        return 2
    worst = max(report.parity_max_abs.values())
    print(
        f"{out}: exported in {report.seconds:.1f} s; parity max |onnxruntime - torch| = {worst:.2e}"
    )
    for name, err in sorted(report.parity_max_abs.items()):
        print(f"  {name:<28} {err:.2e}")
    if report.int8:
        i = report.int8
        print(
            f"  int8 encoders: action error {i['action_max_abs_error_rad_s']:.4f} rad/s; static {i['static_encoder_float_ms']:.2f} -> "
            f"{i['static_encoder_int8_ms']:.2f} ms ({i['static_encoder_speedup']:.2f}x), ego {i['ego_encoder_float_ms']:.2f} -> "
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
