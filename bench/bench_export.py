"""Latency of the exported models: torch eager against onnxruntime float32 and int8
(calibrated), onnxruntime's session settings side by side, and one policy tick through
the runtime's own PolicyRunner with the two encoders in turn or at once, and where each
encoder's time goes by operator (onnxruntime's profiler). One run.

    python bench/bench_export.py [--runs 50] [--presets fast,paper] [--calibrate DATA] [--json]

For the fast preset (small CNN, 96x96 / 64x64 inside the graph) and the paper preset
(ResNet-18 at 200x200 / 84x84), exports an untrained CIVIL model (latency does not depend
on the weights) as float32 and with int8 encoders calibrated on DATA's frames (the int8
parity check is off: the weights are untrained), then times one call of each graph with
batch 1 — what the robot does every frame or policy tick — interleaved, so that machine
noise hits every variant alike. Medians and p99 in ms.

Session settings, one changed at a time from the runtime's default (1 intra-op thread,
all graph optimisations, CPU memory arena on, sequential execution): 2 threads, basic /
extended / no optimisation, no arena, parallel execution. The tick: both encoders and the
policy through ``PolicyRunner`` with 1 and 2 threads, the encoders one after the other
(``encode_static`` then ``encode_ego``) or at once (the ego encoder on a second thread,
as the runtime's encoder threads run them). The operators: each encoder's kernel time per
call by operator type, float32 and int8 (the resizing and the uint8 normalisation are
inside the graph; their share says what moving them to OpenCV could gain).
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from civil.export.onnx_export import FILES, _graphs, export, quantise_model_dir, specs
from civil.runtime.model_dir import SessionSettings
from civil.runtime.policy import PolicyRunner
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
DEFAULT_DATA = Path.home() / "civil-runs/r34/pick/seed0-data.hdf5"
SETTINGS = {
    "default (1 thread, all, arena, sequential)": SessionSettings(),
    "2 threads": SessionSettings(intra_op_threads=2),
    "optimisation basic": SessionSettings(graph_optimization="basic"),
    "optimisation extended": SessionSettings(graph_optimization="extended"),
    "optimisation disabled": SessionSettings(graph_optimization="disabled"),
    "no memory arena": SessionSettings(mem_arena=False),
    "parallel execution": SessionSettings(execution_mode="parallel"),
}


def _time(fn, runs: int) -> list[float]:
    fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _interleaved(fns: dict[str, object], runs: int) -> dict[str, dict[str, float]]:
    timings: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(5):
        for k, fn in fns.items():
            timings[k] += _time(fn, max(1, runs // 5))
    return {
        k: {"p50_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))}
        for k, v in timings.items()
    }


def _session(path: Path, settings: SessionSettings):
    import onnxruntime as ort  # noqa: PLC0415

    return ort.InferenceSession(
        str(path), sess_options=settings.options(), providers=["CPUExecutionProvider"]
    )


def bench_preset(name: str, runs: int, data: Path, work: Path) -> dict[str, dict]:
    torch.set_num_threads(1)
    cfg = preset(name, "civil")
    model = CivilModel(cfg.model, with_causal=True).eval()
    ckpt = work / f"{name}.pt"
    save_checkpoint(ckpt, model, cfg, META, {})
    dirs = {"float32": work / f"{name}-float", "int8": work / f"{name}-int8"}
    export(ckpt, dirs["float32"])
    q = quantise_model_dir(dirs["float32"], dirs["int8"], data, tolerance=1e9)
    ck = load_checkpoint(ckpt)
    graphs = _graphs(ck)
    sp = specs(ck)
    rng = np.random.default_rng(0)
    engines: dict[str, dict] = {}
    settings_rows: dict[str, dict] = {}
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

        def eager(m=module, a=args) -> None:
            with torch.inference_mode():
                m(*a)

        precisions = ("float32",) if role == "policy" else ("float32", "int8")
        fns: dict[str, object] = {"torch eager float32": eager}
        for prec in precisions:
            s = _session(dirs[prec] / FILES[role], SessionSettings())
            fns[f"onnxruntime {prec}"] = lambda s=s, f=feeds: s.run(None, f)
        rows = _interleaved(fns, runs)
        base = rows["torch eager float32"]["p50_ms"]
        for prec in precisions:
            rows[f"onnxruntime {prec}"]["speedup_vs_torch"] = (
                base / rows[f"onnxruntime {prec}"]["p50_ms"]
            )
        engines |= {f"{role} / {k}": v for k, v in rows.items()}
        for prec in precisions:
            fns = {}
            for label, st in SETTINGS.items():
                s = _session(dirs[prec] / FILES[role], st)
                fns[label] = lambda s=s, f=feeds: s.run(None, f)
            rows = _interleaved(fns, runs)
            settings_rows |= {f"{role} {prec} / {k}": v for k, v in rows.items()}
    return {
        "engines": engines,
        "settings": settings_rows,
        "tick": bench_tick(dirs, runs),
        "operators": {
            f"{role} {prec}": op_shares(dirs[prec] / FILES[role], runs)
            for role in ("static_encoder", "ego_encoder")
            for prec in ("float32", "int8")
        },
        "int8_report": q.int8,
    }


def bench_tick(dirs: dict[str, Path], runs: int) -> dict[str, dict[str, float]]:
    """One policy tick with two new frames, through PolicyRunner: encoders, push, act."""
    rng = np.random.default_rng(1)
    static = rng.integers(0, 256, (200, 200, 3), dtype=np.uint8)
    ego = rng.integers(0, 256, (84, 84, 3), dtype=np.uint8)
    state = np.zeros(8, np.float32)
    fns = {}
    worker = ThreadPoolExecutor(1)  # the ego camera's encoder thread
    for prec, d in dirs.items():
        for threads in (1, 2):
            r = PolicyRunner(d, settings=SessionSettings(intra_op_threads=threads))

            def in_turn(r=r) -> None:
                r.push(state, r.encode_static(static), r.encode_ego(ego))
                r.act()

            def at_once(r=r) -> None:
                e = worker.submit(r.encode_ego, ego)
                s = r.encode_static(static)
                r.push(state, s, e.result())
                r.act()

            fns[f"{prec} / {threads} thread(s) / encoders in turn"] = in_turn
            fns[f"{prec} / {threads} thread(s) / encoders at once"] = at_once
    try:
        return _interleaved(fns, runs)
    finally:
        worker.shutdown()


def op_shares(path: Path, runs: int) -> dict[str, float]:
    """An encoder's kernel time per call by operator type (ms), default session settings,
    from onnxruntime's profiler; "total" is their sum."""
    import onnxruntime as ort  # noqa: PLC0415

    opts = SessionSettings().options()
    opts.enable_profiling = True
    with tempfile.TemporaryDirectory() as tmp:
        opts.profile_file_prefix = str(Path(tmp) / "profile")
        sess = ort.InferenceSession(
            str(path), sess_options=opts, providers=["CPUExecutionProvider"]
        )
        spec = sess.get_inputs()[0]
        shape = [d if isinstance(d, int) else 1 for d in spec.shape]
        x = np.random.default_rng(2).integers(0, 256, shape, dtype=np.uint8)
        for _ in range(runs):
            sess.run(None, {spec.name: x})
        events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"] / 1e3 / runs
    out = dict(per_op.most_common())
    out["total"] = sum(per_op.values())
    return out


def _table(title: str, rows: dict[str, dict[str, float]], name: str) -> None:
    print(f"\n{title}")
    print(f"{'preset':<7}{'graph / variant':<66}{'p50 ms':>9}{'p99 ms':>9}{'vs torch':>10}")
    for k, v in rows.items():
        speed = f"{v['speedup_vs_torch']:.2f}x" if "speedup_vs_torch" in v else ""
        print(f"{name:<7}{k:<66}{v['p50_ms']:>9.2f}{v['p99_ms']:>9.2f}{speed:>10}")


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--presets", default="fast,paper", help="comma-separated: fast, paper")
    p.add_argument(
        "--calibrate", type=Path, default=DEFAULT_DATA, help="dataset for the int8 calibration"
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.presets.split(","):
            out[name] = bench_preset(name, args.runs, args.calibrate, Path(tmp))
    for name, res in out.items():
        _table("engines (default session settings)", res["engines"], name)
        _table("onnxruntime session settings", res["settings"], name)
        _table("one tick through PolicyRunner (2 new frames + policy)", res["tick"], name)
        print("\nencoder time by operator (ms per call; share of the total)")
        for graph, ops in res["operators"].items():
            total = ops["total"]
            top = [f"{k} {v:.2f} ({v / total:.0%})" for k, v in ops.items() if k != "total"][:6]
            print(f"{name:<7}{graph:<24} total {total:.2f}: " + ", ".join(top))
    if args.json:
        print(json.dumps({"runs": args.runs, "calibrate": str(args.calibrate), "results": out}))


if __name__ == "__main__":
    main()
