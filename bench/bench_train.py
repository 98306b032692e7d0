"""Benchmark training on this machine: one step of each kind, and whole trainings.

    python bench/bench_train.py [--steps 6] [--presets fast paper] [--json]
    python bench/bench_train.py --end-to-end DATA.hdf5 [--demos 40] [--threads 2]
                                [--methods civil bc] [--baseline-epochs 2] [--json]

Steps: phase 1 end to end (encoders + policy, forward and backward, AdamW) on a batch built
the way the trainer builds it (the preset's windows of k+1 steps in its chunks, each frame
encoded once, with the preset's play frames for L_explicit); the policy alone on cached
features (phase 1's later epochs); and phase 2 (the causal encoders against cached targets).
Synthetic images at the encoders' sizes (the trainer resizes once, when it loads); float32, and bfloat16 autocast too where this CPU
computes it natively. Medians over the timed steps after a warm-up step, side by side.

End to end: the wall time of ``civil-train DATA --preset fast`` per method, as a user runs
it (a subprocess), with each phase's time from the checkpoint's history: phase 1's
end-to-end epochs, its policy epochs on cached features (where the recipe has them), and
phase 2. Beside it, quick estimates of the recipe and of the shorter schedules under trial
(``TRIALS``): a short training of ``--baseline-epochs`` epochs of each kind (end to end,
on cached features, phase 2), extrapolated to the schedule's own epochs (marked as
such), side by side in one run.
``--baseline-only`` skips the whole runs.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from civil.trainer.checkpoint import load_checkpoint
from civil.trainer.config import TrainConfig, preset, with_settings
from civil.trainer.data import Frames, make_batch
from civil.trainer.device import Device, cpu_capability, native_bf16
from civil.trainer.features import encode
from civil.trainer.losses import Phase1, Phase2
from civil.trainer.model import CivilModel

# Schedules timed beside the recipe (the settings civil-train gets with --set): the one
# the recipe replaced (docs/decisions.md), for the speed-up side by side.
TRIALS = {
    "30th round's (100 + 20 end to end)": {
        "train.epochs": 100,
        "train.encoder_epochs": 0,
        "train.phase2_epochs": 20,
        "train.lr_schedule": "halving",
        "train.first_window_weight": 10,
        "model.cnn_strides": "2,1,2,1",
    },
}


def synthetic_rows(history: int, windows: int, chunk: int) -> np.ndarray:
    """Window rows as the trainer's chunked sampler makes them, over fake episodes."""
    rows = []
    for c in range(windows // chunk):
        steps = np.arange(chunk) + 10
        rows.append(c * 100 + np.maximum(steps[:, None] + np.arange(-history, 1)[None, :], 0))
    return np.concatenate(rows)


def synthetic_frames(
    n: int, marker_dim: int, static_hw: tuple[int, int], ego_hw: tuple[int, int]
) -> Frames:
    """Random frames with images at the given sizes (the trainer resizes the cameras'
    images to the encoders' sizes once, when it loads them)."""
    g = torch.Generator().manual_seed(0)
    return Frames(
        static=torch.randint(0, 255, (n, *static_hw, 3), dtype=torch.uint8, generator=g),
        ego=torch.randint(0, 255, (n, *ego_hw, 3), dtype=torch.uint8, generator=g),
        static_mask=torch.ones(n, *static_hw, dtype=torch.uint8),
        ego_mask=torch.ones(n, *ego_hw, dtype=torch.uint8),
        state=torch.randn(n, 8, generator=g) * 0.1,
        markers=torch.randn(n, marker_dim, generator=g),
        actions=torch.randn(n, 8, generator=g) * 0.1,
        episodes=[(c * 100, 100) for c in range(n // 100)],
        play=[],
        meta=None,  # type: ignore[arg-type]  # no step reads it
        seen=[],
    )


def _timed(step, steps: int) -> float:
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        step()
        if i:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def step_times(cfg: TrainConfig, steps: int) -> dict[str, float]:
    """Median seconds of one step of each kind for ``cfg`` (its bf16 as given)."""
    device = Device(torch.device("cpu"), cfg.bf16)
    model = CivilModel(cfg.model, with_causal=True)
    if cfg.bf16:
        model = model.to(memory_format=torch.channels_last)
    rows = synthetic_rows(cfg.model.history, cfg.batch_windows, cfg.chunk)
    batch = make_batch(rows)
    n_frames = len(batch.frames) + cfg.phase1_play_frames
    frames = synthetic_frames(
        int(rows.max()) + 100 + n_frames, cfg.model.marker_dim, cfg.model.static_size,
        cfg.model.ego_size,
    )  # fmt: skip
    losses = Phase1(model, frames, True, cfg.detach_explicit, cfg.first_window_weight, None, 0.0)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    extra = np.arange(len(frames.state) - cfg.phase1_play_frames, len(frames.state))
    shown = torch.from_numpy(np.concatenate([batch.frames, extra]))
    s, e = frames.static[shown], frames.ego[shown]

    def joint() -> None:
        with device.autocast():
            lp, le, _ = losses(batch, s, e, extra if len(extra) else None)
        opt.zero_grad(set_to_none=True)
        (lp + le).backward()
        opt.step()

    cache = encode(model.encoders, frames, batch.frames, True, device, 4, cfg.shift_px)

    def policy() -> None:
        which = np.random.default_rng(0).integers(4, size=len(batch.frames))
        with device.autocast():
            lp, _, _ = losses(batch, cached=cache.take(batch.frames, which))
        opt.zero_grad(set_to_none=True)
        lp.backward()
        opt.step()

    p2 = Phase2(model, True)
    idx = np.arange(cfg.batch_windows)
    targets = cache.take(batch.frames[: cfg.batch_windows])
    s2, e2 = frames.static[torch.from_numpy(idx)], frames.ego[torch.from_numpy(idx)]

    def phase2() -> None:
        with device.autocast():
            lc, le = p2(s2, e2, targets, frames.markers[torch.from_numpy(idx)])
        opt.zero_grad(set_to_none=True)
        (lc + le).backward()
        opt.step()

    return {
        "phase1_end_to_end_s": _timed(joint, steps),
        "phase1_policy_cached_s": _timed(policy, steps),
        "phase2_s": _timed(phase2, steps),
        "windows_per_batch": len(rows),
        "frames_per_batch": len(batch.frames) + len(extra),
    }


def _phase_times(history: dict[str, list[float]], cfg: TrainConfig) -> dict[str, float]:
    """Seconds spent in phase 1's end-to-end epochs, its policy epochs, and phase 2."""
    ends = [0.0, *history["seconds"]]
    out = {"phase1_end_to_end_s": 0.0, "phase1_policy_s": 0.0, "phase2_s": 0.0}
    joint = cfg.encoder_epochs or cfg.epochs
    for i, (phase, epoch) in enumerate(zip(history["phase"], history["epoch"], strict=True)):
        dt = ends[i + 1] - ends[i]
        if phase == 2:
            out["phase2_s"] += dt
        elif epoch < joint:
            out["phase1_end_to_end_s"] += dt
        else:
            out["phase1_policy_s"] += dt
    return out


def _civil_train(
    data: Path, method: str, demos: int, threads: int, settings: dict[str, object]
) -> tuple[float, dict[str, list[float]], TrainConfig]:
    """One ``civil-train --preset fast`` run as a user runs it (a subprocess), with
    ``settings`` (``--set section.K=V``); its wall time (s), history and config."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / f"{method}.pt"
        argv = [
            sys.executable, "-m", "civil.trainer", str(data), "--method", method,
            "--preset", "fast", "--demos", str(demos), "--threads", str(threads),
            "--out", str(out), "--no-progress",
        ]  # fmt: skip
        for k, v in settings.items():
            argv += ["--set", f"{k}={v}"]
        t0 = time.perf_counter()
        subprocess.run(argv, check=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        wall = time.perf_counter() - t0
        ck = load_checkpoint(out)
        return wall, ck.history, ck.config


def end_to_end(data: Path, method: str, demos: int, threads: int) -> dict[str, float]:
    """One ``civil-train`` run of the recipe; wall time and phase times, seconds."""
    wall, history, cfg = _civil_train(data, method, demos, threads, {})
    return {"wall_s": wall, **_phase_times(history, cfg)}


def extrapolated(
    data: Path, method: str, demos: int, threads: int, epochs: int, recipe: dict[str, object]
) -> dict[str, float]:
    """The fast recipe with ``recipe``'s settings, timed over a short training of the same
    kinds of epoch and extrapolated to the recipe's own counts: ``epochs`` end-to-end
    epochs (median), as many on cached features where the recipe has them, and two of
    phase 2 (where the method has it). The first cached epoch and the first phase-2 epoch
    carry the encoding of the cache, once: each counts once, the second for the rest."""
    cfg = with_settings(preset("fast", method), [f"{k}={v}" for k, v in recipe.items()])
    joint = cfg.encoder_epochs or cfg.epochs
    short = {
        **recipe,
        "train.epochs": 2 * epochs if cfg.encoder_epochs else epochs,
        "train.encoder_epochs": epochs if cfg.encoder_epochs else 0,
        "train.phase2_epochs": 2,
    }
    _, h, _ = _civil_train(data, method, demos, threads, short)
    ends = [0.0, *h["seconds"]]
    e2e, cached, p2 = [], [], []
    for i, (phase, epoch) in enumerate(zip(h["phase"], h["epoch"], strict=True)):
        dt = ends[i + 1] - ends[i]
        if phase == 2:
            p2.append(dt)
        elif cfg.encoder_epochs and epoch >= epochs:
            cached.append(dt)
        else:
            e2e.append(dt)

    def first_then(times: list[float], n: int) -> float:
        return times[0] + (n - 1) * times[-1] if times and n else 0.0

    t_e2e = statistics.median(e2e) * joint
    t_cached = first_then(cached, cfg.policy_epochs)
    t_p2 = first_then(p2, cfg.phase2_epochs if cfg.switches.phase2 else 0)
    return {
        "wall_s": t_e2e + t_cached + t_p2,
        "phase1_end_to_end_s": t_e2e,
        "phase1_policy_s": t_cached,
        "phase2_s": t_p2,
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--presets", nargs="+", choices=("fast", "paper"), default=["fast"])
    p.add_argument("--end-to-end", type=Path, metavar="DATA", help="time whole trainings")
    p.add_argument("--demos", type=int, default=40)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--methods", nargs="+", default=["civil", "bc"])
    p.add_argument(
        "--baseline-epochs", type=int, default=2, help="epochs of the extrapolated rows (0: none)"
    )
    p.add_argument("--baseline-only", action="store_true", help="only the extrapolated rows")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    native = native_bf16()
    print(f"CPU {cpu_capability()}, native bfloat16: {'yes' if native else 'no (emulated)'}")
    out: dict = {"cpu": cpu_capability(), "native_bf16": native, "threads": args.threads}
    if args.end_to_end is None:
        rows = {}
        for name in args.presets:
            for bf16 in (False, True) if native else (False,):
                cfg = replace(preset(name, "civil"), bf16=bf16)
                steps = args.steps if name == "fast" else max(2, args.steps // 2)
                rows[f"{name} {'bf16' if bf16 else 'float32'}"] = step_times(cfg, steps)
        print(f"{'step (s, median)':<18}{'phase 1 e2e':>14}{'policy cached':>15}{'phase 2':>10}")
        for k, v in rows.items():
            print(
                f"{k:<18}{v['phase1_end_to_end_s']:>14.3f}{v['phase1_policy_cached_s']:>15.4f}"
                f"{v['phase2_s']:>10.3f}"
            )
        out["steps"] = rows
    else:
        rows = {}
        for method in args.methods:
            if not args.baseline_only:
                rows[f"{method} fast"] = end_to_end(
                    args.end_to_end, method, args.demos, args.threads
                )
            if args.baseline_epochs:
                for name, recipe in (("fast", {}), *TRIALS.items()):
                    rows[f"{method} {name} (extrapolated)"] = extrapolated(
                        args.end_to_end, method, args.demos, args.threads,
                        args.baseline_epochs, recipe,
                    )  # fmt: skip
        print(f"{'training (s)':<42}{'wall':>9}{'p1 e2e':>9}{'p1 policy':>11}{'phase 2':>9}")
        for k, v in rows.items():
            print(
                f"{k:<42}{v['wall_s']:>9.0f}{v['phase1_end_to_end_s']:>9.0f}"
                f"{v['phase1_policy_s']:>11.0f}{v['phase2_s']:>9.0f}"
            )
        out["end_to_end"] = rows
    if args.json:
        print(json.dumps(out))


if __name__ == "__main__":
    main()
