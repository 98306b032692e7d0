"""Does the policy make the light's decision at the first step of a demonstration?

    python bench/first_decision.py MODEL.pt [MODEL.pt ...] --data DATA.hdf5 [--json]

In light and stack the first action already heads for one of two marked objects, and only
the light says which; from the second step on, the hand's own position says it too, so a
policy can fit every later step without ever reading the light and, in closed loop, start
toward neither. Per checkpoint and per split of the demonstrations (the trainer's
training and validation episodes), this runs the policy on each episode's first window and
counts the episodes whose predicted horizontal velocity points more toward the target than
toward the other object. It does so with the encoders the robot runs (the causal ones,
unmasked images) and, for methods that have them, with the phase-1 encoders on the masked
images they were trained on: the two differ where phase 2 lost what f_psi had.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from civil.dataset.format import Dataset
from civil.trainer.checkpoint import load_checkpoint
from civil.trainer.data import load_frames, split_episodes, windows
from civil.trainer.train import _images

TASKS = ("light", "stack")  # a choice between their two marked objects


def first_windows(frames, episodes: list[int], history: int) -> np.ndarray:
    return np.stack([windows(frames, [e], history)[0] for e in episodes])


def heads_for_target(velocity: np.ndarray, hand: np.ndarray, target: np.ndarray, other: np.ndarray):
    """Per row, whether the horizontal velocity points more toward the target than the other."""

    def toward(goal: np.ndarray) -> np.ndarray:
        d = goal - hand
        return (velocity * d).sum(-1) / np.linalg.norm(d, axis=-1)

    return toward(target) > toward(other)


def decisions(ck, frames, rows: np.ndarray, objects: np.ndarray, phase1: bool) -> np.ndarray:
    model = ck.model
    encoders = model.encoders if phase1 else model.run_encoders()
    flat, inverse = np.unique(rows, return_inverse=True)
    with torch.no_grad():
        ex, im, eg = encoders(*_images(frames, flat, use_mask=phase1))
        idx = torch.from_numpy(inverse.reshape(rows.shape))
        state = frames.state[torch.from_numpy(rows)]
        out = model.policy_forward(state, ex[idx], im[idx], eg[idx])
        if model.cfg.action_space == "cartesian":
            v = (out[:, :6] * model.twist_std + model.twist_mean)[:, :2]
        else:
            q, dq = state[:, -1, :7], out[:, :7] * model.action_std[:7] + model.action_mean[:7]
            v = model.kinematics.twist(q, dq)[:, :2]
        hand = model.kinematics(state[:, -1, :7])[:, :2]
    return heads_for_target(v.numpy(), hand.numpy(), objects[:, 0], objects[:, 1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("models", type=Path, nargs="+")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    frames = load_frames(args.data, 0, 0)
    if frames.meta.task not in TASKS:
        p.error(
            f"{args.data}: a {frames.meta.task} dataset; the first decision is light's and stack's"
        )
    objects = []  # per demonstration: (target xy, other xy)
    with Dataset(args.data) as ds:
        for name in ds.names(False):
            sc = json.loads(ds.group(name, False).attrs["scenario"])
            pos = {o["name"]: o["position"][:2] for o in sc["scene"]["objects"]}
            other = next(n for n in sc["marked"] if n != sc["target"])
            objects.append((pos[sc["target"]], pos[other]))
    objects = np.asarray(objects, np.float32)
    results = []
    for path in args.models:
        ck = load_checkpoint(path)
        n = ck.config.demos or len(frames.episodes)
        splits = dict(
            zip(
                ("train", "val"),
                split_episodes(n, ck.config.val_fraction, ck.config.seed),
                strict=True,
            )
        )
        views = [("runtime", False)] + (
            [("phase1", True)] if ck.config.switches.masked_phase1 else []
        )
        for split, eps in splits.items():
            rows = first_windows(frames, eps, ck.model.cfg.history)
            for view, phase1 in views:
                right = decisions(ck, frames, rows, objects[eps], phase1)
                results.append(
                    {
                        "model": str(path),
                        "method": ck.config.method,
                        "split": split,
                        "encoders": view,
                        "episodes": len(eps),
                        "heads_for_target": float(right.mean()),
                    }
                )
    if args.json:
        print(json.dumps(results))
        return 0
    print("| model | method | split | encoders | episodes | first step heads for the target |")
    print("|---|---|---|---|---:|---:|")
    for r in results:
        print(
            f"| {r['model']} | {r['method']} | {r['split']} | {r['encoders']} | {r['episodes']} | {r['heads_for_target']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
