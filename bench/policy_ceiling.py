"""The policy's ceiling: the policy transformer and action network trained alone on the
ground-truth marker positions (no images), then run closed loop in the simulator with the
ground-truth positions as its explicit features.

    python bench/policy_ceiling.py DATA.hdf5 [--epochs 100] [--no-grasp-point]
                                   [--history 4] [--episodes 10] [--json]
                                   [--marker-tokens] [--readout mean|query] [--marker-select]
                                   [--select-mixture] [--select-target-weight W]
                                   [--shared-marker-norm]
                                   [--first-window-weight W] [--target-only]

What it answers: with perfect features, how often does the policy succeed? Whatever the
encoders do, a CIVIL policy cannot do better than this, so it separates "the encoders do
not localise the block" from "the policy cannot act on where the block is". Training uses
the same windows, normalisation, losses and optimiser as ``civil-train``'s phase 1; the
implicit and egocentric features are zero, except on light and stack, where the first
implicit feature is the true light (+1 on, -1 off): the one thing there the markers do not
say. A marker out of view keeps its last reading. Runs in-process (SimEnv), not through
the runtime: it measures the learning problem, not the robot loop.

On light and stack it also says how each test and train episode ended, with
``bench/outcomes.py``'s decisive moment (light: the lowest press; stack: the first
release): ``{split}_went_target`` / ``_other`` / ``_elsewhere`` / ``_never`` and the
median horizontal distance then to the target. Stack adds the red block's height then
above where it would sit on the target (``{split}_release_height_mm_median``): a block let
go high drops and may slide off.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the other bench scripts

from outcomes import OUTCOMES, Moment

from civil.dataset.annotate import marker_readings, visible
from civil.dataset.format import Dataset
from civil.runtime.controller import Gripper
from civil.sim_robot.env import SimEnv
from civil.sim_robot.tasks import sample_scenario
from civil.sim_robot.world import static_camera_pose
from civil.trainer.config import ACTION_SPACES, READOUTS, preset
from civil.trainer.data import (
    MIN_STD,
    Normalisation,
    episode_frames,
    first_frames,
    load_frames,
    split_episodes,
    windows,
)
from civil.trainer.model import CivilModel, Policy
from civil.trainer.train import first_weighted, gate_loss, reached_markers


def pooled_marker_norm(frames, episodes: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The marker statistics (mean, std), each (6m,), of all slots pooled per number."""
    idx = torch.from_numpy(episode_frames(frames.episodes, episodes))
    rows = frames.markers[idx].reshape(len(idx), -1, 6)
    m = rows.shape[1]
    rows = rows.reshape(-1, 6)
    rows = rows[~torch.isnan(rows).any(dim=1)]
    mean, std = rows.mean(0), rows.std(0).clamp_min(MIN_STD)
    return mean.repeat(m), std.repeat(m)


def positions_only(markers: torch.Tensor) -> torch.Tensor:
    """Normalised marker readings with the rotations zeroed (positions only)."""
    out = markers.clone()
    n = out.shape[-1] // 6
    for i in range(n):
        out[..., 6 * i + 3 : 6 * i + 6] = 0
    return out


def carried_forward(markers: torch.Tensor, spans: list[tuple[int, int]]) -> torch.Tensor:
    """Where a marker was not seen (NaN), its last reading in the episode (zeros at first)."""
    out = markers.clone()
    for start, length in spans:
        last = torch.zeros(out.shape[1])
        for i in range(start, start + length):
            out[i] = hold(out[i], last)
            last = out[i]
    return out


def hold(reading: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """Each marker's 6 numbers from ``reading``, or from ``last`` where it was not seen."""
    out = reading.clone()
    for i in range(out.shape[-1] // 6):
        sl = slice(6 * i, 6 * i + 6)
        if torch.isnan(out[..., sl]).any():
            out[..., sl] = last[..., sl]
    return out


def light_of_demos(path: Path) -> list[float]:
    """Per demonstration (load_frames' order), +1 where its light is on, -1 where off."""
    with Dataset(path) as ds:
        return [
            1.0 if json.loads(ds.group(n).attrs["scenario"])["light_on"] else -1.0
            for n in ds.names()
        ]


def summarise_moments(split: str, moments: list[Moment]) -> dict[str, float]:
    """Fractions of each outcome, and the medians of the distance and (stack) height."""
    n = len(moments)
    out = {f"{split}_went_{k}": sum(m.outcome == k for m in moments) / n for k in OUTCOMES}
    for key, values in (
        ("to_target_mm_median", [m.to_target_m for m in moments]),
        ("release_height_mm_median", [m.height for m in moments]),
    ):
        finite = [v for v in values if np.isfinite(v)]
        if finite:
            out[f"{split}_{key}"] = 1000 * float(np.median(finite))
    return out


def targets_of_demos(path: Path, marked: tuple[str, ...]) -> list[int]:
    """Per demonstration (load_frames' order), which marker slot its target is."""
    with Dataset(path) as ds:
        return [
            marked.index(json.loads(ds.group(n).attrs["scenario"])["target"]) for n in ds.names()
        ]


def target_everywhere(readings: torch.Tensor, target: int) -> torch.Tensor:
    """Marker readings (..., 6m) with every slot reading the target's (``--target-only``)."""
    n = readings.shape[-1] // 6
    return readings[..., 6 * target : 6 * target + 6].repeat(*([1] * (readings.dim() - 1)), n)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path)
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--history", type=int, default=4)
    p.add_argument("--no-grasp-point", action="store_true")
    p.add_argument("--action-space", choices=ACTION_SPACES, default="joint")
    p.add_argument("--relative-markers", action="store_true")
    p.add_argument(
        "--target-only",
        action="store_true",
        help="light, stack: every marker slot reads the target's, so there is no choice "
        "left to make (what the choice costs the policy)",
    )
    p.add_argument("--marker-tokens", action="store_true", help="one explicit token per marker")
    p.add_argument(
        "--marker-select",
        action="store_true",
        help="the explicit token holds one marker, chosen by a softmax over the implicit features",
    )
    p.add_argument(
        "--select-mixture",
        action="store_true",
        help="with --marker-select, train its gate as a mixture of experts over the markers "
        "and feed the chosen marker's row alone",
    )
    p.add_argument(
        "--select-target-weight",
        type=float,
        default=0.0,
        help="with --marker-select, add this times the cross-entropy of the gate against the "
        "marker each demonstration reached (civil-train --select-target-weight)",
    )
    p.add_argument(
        "--route-by-label",
        action="store_true",
        help="with --select-mixture, each window's policy error on the marker its "
        "demonstration reached alone, not weighed by the gate (which then learns from "
        "--select-target-weight alone)",
    )
    p.add_argument(
        "--shared-marker-norm",
        action="store_true",
        help="normalise every marker slot with the statistics of all slots pooled, so one "
        "position reads the same in either slot (with --marker-select: one mapping to learn)",
    )
    p.add_argument(
        "--select-gain",
        type=float,
        help="with --marker-select, the gain of its logits (default: the policy's, "
        f"{Policy.SELECT_GAIN:g})",
    )
    p.add_argument(
        "--readout",
        choices=READOUTS,
        default="mean",
        help="what the action network reads: the mean of the last step's tokens, or a query token",
    )
    p.add_argument(
        "--first-window-weight",
        type=float,
        default=1.0,
        help="weight in the loss of each demonstration's first window, as civil-train's",
    )
    p.add_argument("--episodes", type=int, default=10, help="per split (train, test)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    frames = load_frames(args.data)
    task = frames.meta.task
    if args.select_target_weight and not (args.marker_select and task != "pick"):
        p.error("--select-target-weight needs --marker-select and a task with a choice")
    if args.route_by_label and not (args.select_mixture and args.select_target_weight):
        p.error(
            "--route-by-label needs --select-mixture and --select-target-weight to teach the gate"
        )
    if args.target_only and task == "pick":
        p.error("--target-only: pick has one marker, there is no choice to take away")
    if args.target_only:
        for (start, length), t in zip(
            frames.episodes, targets_of_demos(args.data, frames.meta.marked), strict=True
        ):
            rows = slice(start, start + length)
            frames.markers[rows] = target_everywhere(frames.markers[rows], t)
    cfg = preset(
        "fast",
        "civil",
        history=args.history,
        grasp_point=not args.no_grasp_point,
        action_space=args.action_space,
    ).model
    cfg = replace(
        cfg,
        marker_dim=frames.meta.marker_dim,
        relative_markers=args.relative_markers,
        marker_tokens=args.marker_tokens,
        marker_select=args.marker_select,
        select_mixture=args.select_mixture,
        readout=args.readout,
    )
    train_eps, val_eps = split_episodes(len(frames.episodes), 0.1, args.seed)
    norm = Normalisation.fit(frames, train_eps)
    model = CivilModel(cfg, with_causal=False)
    norm.load_into(model)
    if args.shared_marker_norm:
        pooled = pooled_marker_norm(frames, train_eps)
        model.marker_mean.copy_(pooled[0])
        model.marker_std.copy_(pooled[1])
    if args.select_gain is not None:
        model.policy.SELECT_GAIN = args.select_gain
    markers = positions_only(
        carried_forward((frames.markers - model.marker_mean) / model.marker_std, frames.episodes)
    )
    first = torch.from_numpy(first_frames(frames))
    reached = reached_markers(model, frames)  # the trainer's label: where each demo went
    implicit = torch.zeros(len(frames.state), cfg.static_implicit_dim)
    if task != "pick":
        for (start, length), on in zip(frames.episodes, light_of_demos(args.data), strict=True):
            implicit[start : start + length, 0] = on

    def loss(rows: np.ndarray, first_weight: float = 1.0) -> torch.Tensor:
        r = torch.from_numpy(rows)
        zeros = torch.zeros(*rows.shape, cfg.static_implicit_dim)
        last = torch.from_numpy(rows[:, -1])
        target = model.policy_target(frames.state[last], frames.actions[last])
        route = reached[last] if args.route_by_label else None
        per_window = model.policy_error(
            frames.state[r], markers[r], implicit[r], zeros, target, route
        )
        out = first_weighted(per_window, first[last], first_weight)
        if args.select_target_weight and model.training:
            gate = model.policy.selection(implicit[last], zeros[:, -1])
            out = out + args.select_target_weight * gate_loss(gate, reached[last])
        return out

    opt = torch.optim.AdamW(model.policy.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, args.epochs // 3), gamma=0.5)
    train_rows = windows(frames, train_eps, cfg.history)
    val_rows = windows(frames, val_eps, cfg.history)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    for _ in range(args.epochs):
        model.train()
        for b in np.array_split(rng.permutation(len(train_rows)), max(1, len(train_rows) // 128)):
            opt.zero_grad(set_to_none=True)
            loss(train_rows[b], args.first_window_weight).backward()
            opt.step()
        sched.step()
    model.eval()
    with torch.no_grad():
        fit = {"train_action_mse": float(loss(train_rows)), "val_action_mse": float(loss(val_rows))}
        if model.policy.select is not None:  # the gate's weights over the markers, per light
            for name, light in (("on", 1.0), ("off", -1.0)):
                x = torch.zeros(1, cfg.static_implicit_dim)
                x[0, 0] = light
                w = model.policy.selection(x, torch.zeros(1, cfg.ego_dim))[0]
                fit[f"select_light_{name}"] = [round(float(v), 4) for v in w]
    train_s = time.perf_counter() - t0

    env = SimEnv(render=True)
    camera = static_camera_pose()
    results: dict[str, float] = {}
    try:
        for split in ("train", "test"):
            outcomes: list[tuple[bool, bool]] = []  # (seen, success) per scenario
            moments: list[Moment] = []
            for seed in range(args.episodes):
                scenario = sample_scenario(task, split, seed)
                obs = env.reset(scenario)
                marked = [env.world.objects[n] for n in scenario.marked]
                moment = Moment(env, scenario) if task != "pick" else None
                window: deque = deque(maxlen=cfg.window)
                gripper = Gripper(bool(scenario.in_gripper))
                explicit = torch.zeros(1, cfg.marker_dim)
                light = torch.zeros(1, cfg.static_implicit_dim)
                if task != "pick":
                    light[0, 0] = 1.0 if scenario.light_on else -1.0
                for _ in range(200):
                    b = torch.from_numpy(
                        marker_readings(
                            [env.world.object_pose(n) for n in scenario.marked],
                            visible(obs.static_seg, marked),
                            camera,
                        )
                    )
                    if args.target_only:
                        b = target_everywhere(b, scenario.marked.index(scenario.target))
                    reading = (b[None] - model.marker_mean) / model.marker_std
                    explicit = positions_only(hold(reading, explicit))
                    zeros = torch.zeros(1, cfg.static_implicit_dim)
                    step = (torch.from_numpy(obs.state)[None], explicit, light, zeros)
                    window.extend([step] * (cfg.window if not window else 1))
                    cols = [torch.stack([w[i] for w in window], 1) for i in range(4)]
                    with torch.no_grad():
                        a = model.act(*cols)[0].numpy()
                    was = gripper.closed
                    closed = gripper.update(float(a[7]))
                    if moment is not None:
                        moment.watch(was, closed)
                    env.step(np.append(a[:7], float(closed)))
                    obs = env.observe()
                    if env.success() or env.failed:
                        break
                outcomes.append((scenario.seen, bool(env.success())))
                if moment is not None:
                    moment.end(bool(env.success()))
                    moments.append(moment)
            results[f"{split}_success_rate"] = sum(ok for _, ok in outcomes) / args.episodes
            for name, seen in (("seen", True), ("unseen", False)):
                part = [ok for s, ok in outcomes if s == seen]
                results[f"{split}_{name}_success_rate"] = (
                    sum(part) / len(part) if part else float("nan")
                )
                results[f"{split}_{name}_episodes"] = len(part)
            if moments:
                results.update(summarise_moments(split, moments))
    finally:
        env.close()
    out = {
        "data": str(args.data),
        "task": task,
        "epochs": args.epochs,
        "history": args.history,
        "grasp_point": cfg.grasp_point,
        "action_space": cfg.action_space,
        "relative_markers": cfg.relative_markers,
        "target_only": args.target_only,
        "marker_tokens": cfg.marker_tokens,
        "marker_select": cfg.marker_select,
        "select_mixture": cfg.select_mixture,
        "select_target_weight": args.select_target_weight,
        "route_by_label": args.route_by_label,
        "shared_marker_norm": args.shared_marker_norm,
        "select_gain": model.policy.SELECT_GAIN if cfg.marker_select else None,
        "readout": cfg.readout,
        "first_window_weight": args.first_window_weight,
        "episodes_per_split": args.episodes,
        **fit,
        **results,
        "train_seconds": train_s,
    }
    if args.json:
        print(json.dumps(out))
    else:
        print("| metric | value |\n| --- | ---: |")
        for k, v in out.items():
            print(f"| {k} | {v:.4f} |" if isinstance(v, float) else f"| {k} | {v} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
