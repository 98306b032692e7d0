"""Benchmark training throughput of the CIVIL model on this machine's CPU.

    python bench/bench_train.py [--steps 6] [--data data/pick40.hdf5 --full] [--json]

Phase-1 training steps (encoders + policy, forward and backward, AdamW) on batches built
the way the trainer builds them (the preset's windows of k+1 = 5 steps in the preset's
chunks, each frame encoded once), for the fast and the paper presets, in bfloat16 autocast with
channels_last and in plain float32, side by side in one run. Reported: samples (windows)
per second, median over the timed steps after a warm-up step. ``--chunk N ...``: the fast
preset in bf16 again with chunks of N windows (more demonstrations per batch, more frames
to encode).

With ``--full``, also the wall time of a whole ``fast`` training (both phases) of the
``civil`` method on ``--data``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from civil.trainer.config import preset
from civil.trainer.data import make_batch
from civil.trainer.model import CivilModel
from civil.trainer.train import Phase1, _autocast, native_bf16


def synthetic_batch(history: int, windows: int, chunk: int) -> tuple[np.ndarray, int]:
    """Window rows as the trainer's chunked sampler makes them, over fake episodes."""
    rows = []
    n_chunks = windows // chunk
    for c in range(n_chunks):
        start = c * 1000
        steps = np.arange(chunk) + 10
        rows.append(start + np.maximum(steps[:, None] + np.arange(-history, 1)[None, :], 0))
    rows = np.concatenate(rows)
    return rows, int(rows.max()) + 1


class _Frames:
    def __init__(
        self, n: int, static_hw: tuple[int, int], ego_hw: tuple[int, int], marker_dim: int
    ) -> None:
        g = torch.Generator().manual_seed(0)
        self.static = torch.randint(0, 255, (n, *static_hw, 3), dtype=torch.uint8, generator=g)
        self.ego = torch.randint(0, 255, (n, *ego_hw, 3), dtype=torch.uint8, generator=g)
        self.state = torch.randn(n, 8, generator=g)
        self.actions = torch.randn(n, 8, generator=g)
        self.markers = torch.randn(n, marker_dim, generator=g)


def throughput(
    preset_name: str, bf16: bool, steps: int, chunk: int | None = None
) -> dict[str, float]:
    cfg = replace(preset(preset_name, "civil"), bf16=bf16)
    if chunk is not None:
        cfg = replace(cfg, chunk=chunk)
    model = CivilModel(cfg.model, with_causal=False)
    if bf16:
        model = model.to(memory_format=torch.channels_last)
    rows, n = synthetic_batch(cfg.model.history, cfg.batch_windows, cfg.chunk)
    batch = make_batch(rows)
    # Only the frames the batch uses are materialised.
    frames = _Frames(n, (200, 200), (84, 84), cfg.model.marker_dim)
    phase1 = Phase1(model, marker_loss=True)
    params = list(model.encoders.parameters()) + list(model.policy.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.lr)
    idx = torch.from_numpy(batch.frames)
    s, e = frames.static[idx], frames.ego[idx]
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        with _autocast(bf16):
            lp, le, _ = phase1(s, e, batch, frames)
        loss = lp + le
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {
        "samples_per_s": len(rows) / med,
        "frames_per_s": len(batch.frames) / med,
        "step_s_median": med,
        "windows_per_batch": len(rows),
        "frames_per_batch": len(batch.frames),
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--data", type=Path, help="a pick dataset for --full")
    p.add_argument(
        "--full", action="store_true", help="also time a whole fast civil training on --data"
    )
    p.add_argument(
        "--chunk",
        type=int,
        nargs="*",
        default=[16],
        help="also the fast preset in bf16 with these chunk sizes (civil-train --chunk; "
        "default 16, the preset's before the seventh round)",
    )
    p.add_argument(
        "--presets",
        nargs="+",
        choices=("fast", "paper"),
        default=["fast", "paper"],
        help="which presets to time (default both)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    native = native_bf16()
    print(f"native bfloat16 on this CPU: {'yes' if native else 'no (emulated)'}")
    results: dict[str, dict[str, float]] = {}
    for name in args.presets:
        for bf16 in (True, False):
            key = f"{name} {'bf16+channels_last' if bf16 else 'float32'}"
            results[key] = throughput(
                name, bf16, args.steps if name == "fast" else max(2, args.steps // 2)
            )
            if name == "fast" and bf16:
                for chunk in args.chunk:
                    results[f"{key} chunk {chunk}"] = throughput(name, bf16, args.steps, chunk)
    print(f"{'configuration':<32}{'samples/s':>12}{'frames/s':>12}{'step (s)':>12}")
    for k, v in results.items():
        print(
            f"{k:<32}{v['samples_per_s']:>12.1f}{v['frames_per_s']:>12.1f}{v['step_s_median']:>12.3f}"
        )
    for name in args.presets:
        ratio = (
            results[f"{name} bf16+channels_last"]["samples_per_s"]
            / results[f"{name} float32"]["samples_per_s"]
        )
        print(f"{name}: bf16 is {ratio:.2f}x float32")
    for chunk in args.chunk if "fast" in args.presets else []:
        ratio = (
            results["fast bf16+channels_last"]["step_s_median"]
            / results[f"fast bf16+channels_last chunk {chunk}"]["step_s_median"]
        )
        print(f"fast bf16: a step with chunks of {chunk} runs at {ratio:.2f}x the preset's speed")
    out: dict = {"native_bf16": native, "throughput": results}
    if args.full:
        if args.data is None:
            p.error("--full needs --data")
        from civil.trainer.train import train  # noqa: PLC0415

        t0 = time.perf_counter()
        result = train(args.data, preset("fast", "civil"))
        wall = time.perf_counter() - t0
        best = min(v for v in result.history["val_action_mse"] if np.isfinite(v))
        print(
            f"fast civil training on {args.data}: {wall:.0f} s wall, best validation action MSE {best:.4f}"
        )
        out["fast_civil_wall_s"] = wall
        out["fast_civil_best_val_mse"] = best
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
