"""Latency of the exported models: onnxruntime against torch eager, same inputs, one run.

    python bench/bench_export.py [--runs 50] [--threads 1] [--json]

For the fast preset (small CNN, 96x96 / 64x64 inside the graph) and the paper preset
(ResNet-18 at 200x200 / 84x84), exports an untrained CIVIL model (latency does not depend
on the weights) as float32 and with int8 encoders, then times one call of each graph with
batch 1 — what the robot does every frame or policy tick — in onnxruntime and in torch
eager mode, interleaved. Medians and p99 in ms.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from civil.export.onnx_export import FILES, _graphs, export, specs
from civil.trainer.checkpoint import load_checkpoint, save_checkpoint
from civil.trainer.config import preset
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
}


def _time(fn, runs: int) -> list[float]:
    fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def bench_preset(name: str, runs: int, threads: int, work: Path) -> dict[str, dict[str, float]]:
    torch.set_num_threads(threads)
    cfg = preset(name, "civil")
    model = CivilModel(cfg.model, with_causal=True).eval()
    ckpt = work / f"{name}.pt"
    save_checkpoint(ckpt, model, cfg, META, {})
    export(ckpt, work / f"{name}-float")
    export(ckpt, work / f"{name}-int8", int8=True)
    ck = load_checkpoint(ckpt)
    graphs = _graphs(ck)
    sp = specs(ck)
    rng = np.random.default_rng(0)
    results = {}
    for role, module in graphs.items():
        ins = sp[role][0]
        example = tuple(
            rng.integers(0, 256, t.shape, dtype=np.uint8)
            if t.dtype == "uint8"
            else rng.standard_normal(t.shape).astype(np.float32)
            for t in ins
        )
        feeds = {t.name: a for t, a in zip(ins, example, strict=True)}
        args = tuple(torch.from_numpy(a) for a in example)
        sessions = {
            "onnxruntime float32": _ort_threads(work / f"{name}-float" / FILES[role], threads)
        }
        if role != "policy":
            sessions["onnxruntime int8"] = _ort_threads(
                work / f"{name}-int8" / FILES[role], threads
            )

        def eager(m=module, a=args) -> None:
            with torch.inference_mode():
                m(*a)

        timings = {"torch eager float32": []} | {k: [] for k in sessions}
        for _ in range(5):  # interleave, so that machine noise hits every variant alike
            timings["torch eager float32"] += _time(eager, runs // 5)
            for k, s in sessions.items():
                timings[k] += _time(lambda s=s, f=feeds: s.run(None, f), runs // 5)
        for k, v in timings.items():
            results[f"{role} / {k}"] = {
                "p50_ms": float(np.median(v)),
                "p99_ms": float(np.percentile(v, 99)),
            }
        base = np.median(timings["torch eager float32"])
        results[f"{role} / onnxruntime float32"]["speedup_vs_torch"] = float(
            base / np.median(timings["onnxruntime float32"])
        )
        if role != "policy":
            results[f"{role} / onnxruntime int8"]["speedup_vs_torch"] = float(
                base / np.median(timings["onnxruntime int8"])
            )
    return results


def _ort_threads(path: Path, threads: int):
    import onnxruntime as ort  # noqa: PLC0415

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--threads", type=int, default=1, help="intra-op threads for both engines")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("fast", "paper"):
            out[name] = bench_preset(name, args.runs, args.threads, Path(tmp))
    print(f"{'preset':<7}{'graph / engine':<44}{'p50 ms':>9}{'p99 ms':>9}{'vs torch':>10}")
    for name, rows in out.items():
        for k, v in rows.items():
            speed = f"{v['speedup_vs_torch']:.2f}x" if "speedup_vs_torch" in v else ""
            print(f"{name:<7}{k:<44}{v['p50_ms']:>9.2f}{v['p99_ms']:>9.2f}{speed:>10}")
    if args.json:
        print(json.dumps({"threads": args.threads, "runs": args.runs, "results": out}))


if __name__ == "__main__":
    main()
