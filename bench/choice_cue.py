"""How much does the other marked object's position say about the target's?

    python bench/choice_cue.py [--tasks light stack] [--split train] [--scenes 400] [--json]

On light and stack two objects are marked and the light names the target. A policy that
must choose one of them can learn to read either: the target's position says where to go,
but so may the other's, if the scenarios place the two objects in a pattern. This fits,
per axis of the table, an affine map from the other object's (x, y) to the target's over
the split's scenarios (no simulation, the scenarios only) and reports its R^2 and the
residual's standard deviation in mm, beside the target's own spread. An R^2 near 1 means
the other object alone nearly says where the target is; near 0, nothing.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from civil.sim_robot.tasks import SPLITS, sample_scenario

TASKS_WITH_A_CHOICE = ("light", "stack")


def positions(task: str, split: str, scenes: int) -> tuple[np.ndarray, np.ndarray]:
    """(target xy, other marked object's xy), each (scenes, 2), in m."""
    target, other = [], []
    for seed in range(scenes):
        sc = sample_scenario(task, split, seed)
        where = {o.name: o.position[:2] for o in sc.scene.objects}
        (rest,) = [n for n in sc.marked if n != sc.target]
        target.append(where[sc.target])
        other.append(where[rest])
    return np.asarray(target), np.asarray(other)


def cue(task: str, split: str, scenes: int) -> dict[str, float]:
    target, other = positions(task, split, scenes)
    design = np.column_stack([other, np.ones(len(other))])
    out: dict[str, float] = {"task": task, "split": split, "scenes": scenes}
    for axis, name in enumerate("xy"):
        coef, *_ = np.linalg.lstsq(design, target[:, axis], rcond=None)
        residual = target[:, axis] - design @ coef
        spread = target[:, axis].std()
        out[f"{name}_r2"] = float(1 - residual.var() / spread**2)
        out[f"{name}_residual_mm"] = float(residual.std() * 1000)
        out[f"{name}_target_spread_mm"] = float(spread * 1000)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", choices=TASKS_WITH_A_CHOICE, default=TASKS_WITH_A_CHOICE)
    p.add_argument("--split", choices=SPLITS, default="train")
    p.add_argument("--scenes", type=int, default=400)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.scenes < 3:
        p.error("--scenes must be at least 3 (an affine map of two numbers)")
    rows = [cue(task, args.split, args.scenes) for task in args.tasks]
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"| {args.split} scenes | R^2 x / y | residual x / y (mm) | target's spread x / y (mm) |")
    print("|---|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['task']} ({r['scenes']}) | {r['x_r2']:.2f} / {r['y_r2']:.2f} "
            f"| {r['x_residual_mm']:.0f} / {r['y_residual_mm']:.0f} "
            f"| {r['x_target_spread_mm']:.0f} / {r['y_target_spread_mm']:.0f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
