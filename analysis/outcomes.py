"""Why light and stack policies fail: the wrong choice, or the right choice done
imprecisely? Per episode, where the hand went down and what it chose.

    python -m civil.analysis.outcomes MODEL_DIR [MODEL_DIR ...] [--split test] [--episodes 20]
                                      [--seed 500000] [--json]

Both tasks are a choice between two marked objects read from the light: light presses the
green button (light on) or the blue one (off), stack puts the held red block on the blue
block (on) or the pink one (off). Per episode it records the decisive moment:

- light: the lowest the fingertip went (grasp point below 6 cm), and how far it was then,
  horizontally, from the target button and from the other one (a press counts within
  3.5 cm and 4.5 cm high); an episode whose press counted before the grasp point went
  that low, where the hand ended;
- stack: the first time the gripper opened, and how far the red block was then,
  horizontally, from the target block and from the other one (a stack counts within 3 cm).

It classifies the moment as ``target`` or ``other`` (within ``--near`` of it, 5 cm by
default), ``elsewhere`` or ``never``, and adds the medians of both distances. Whatever
the distance, the nearer of the two objects is the one the policy chose: on the
scenarios where the toy block's colour says the opposite of the light (half of the test
split; none of the train split), ``follows_toy`` is the fraction in which it chose the
object the toy's colour points to, the causal confusion the tasks are built to show. For models
that supervise explicit features (civil, explicit), their median error on both marked
objects on the frames where each is in view. A policy that chooses by the distractor (the
toy block's colour, on the test split) goes to the other object about half the time; one
that chooses right but lands off the target shows as ``elsewhere`` with a small
target distance.

Runs the exported ONNX models in-process with the simulator (SimEnv), the runtime's
onnxruntime sessions but not the robot loop, on the same scenarios for every model.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from civil.dataset.annotate import marker_readings, visible
from civil.runtime.controller import Gripper
from civil.runtime.policy import PolicyRunner
from civil.sim_robot.env import SimEnv
from civil.sim_robot.tasks import BLOCK, TOY_ON_RGBA, sample_scenario
from civil.sim_robot.world import static_camera_pose

LOW_M = 0.06  # grasp point height under which a light policy is going for a button
MAX_STEPS = 200  # 20 s at 10 Hz, the runtime's episode limit
OUTCOMES = ("target", "other", "elsewhere", "never")
TASKS = ("light", "stack")
NEAR_M = 0.05  # m: a decisive moment within this of an object is at it (--near's default)


def other_object(marked: tuple[str, ...], target: str) -> str:
    """The marked object that is not the target: light and stack mark exactly their two."""
    return next(n for n in marked if n != target)


def classify(point: np.ndarray | None, target: np.ndarray, other: np.ndarray, near: float) -> str:
    """Which of the two objects the decisive point is within ``near`` of (the nearer one)."""
    if point is None:
        return "never"
    d_target = float(np.linalg.norm(point - target))
    d_other = float(np.linalg.norm(point - other))
    if min(d_target, d_other) > near:
        return "elsewhere"
    return "target" if d_target <= d_other else "other"


class Moment:
    """An episode's decisive moment: where the hand pressed lowest (light) or the red block
    was at the first release (stack), against the target and the other marked object."""

    def __init__(self, env: SimEnv, scenario, near: float = NEAR_M) -> None:
        self.env, self.task, self.near = env, scenario.task, near
        self.names = (scenario.target, other_object(scenario.marked, scenario.target))
        self.target, self.other = (env.world.object_pose(n)[0] for n in self.names)
        self.point: np.ndarray | None = None
        self.height = np.nan  # m, stack: the red block above its place on the target
        self._lowest = np.inf

    def watch(self, was_closed: bool, closed: bool) -> None:
        """Called each step before the action, with the gripper before and after it."""
        if self.task == "light":
            hand = self.env.world.grasp_pose()[0]
            if hand[2] < LOW_M and hand[2] < self._lowest:
                self._lowest, self.point = float(hand[2]), np.asarray(hand[:2])
        elif was_closed and not closed and self.point is None:
            red = self.env.world.object_pose("red block")[0]
            self.point = np.asarray(red[:2])
            self.height = float(red[2] - (self.target[2] + BLOCK))

    def end(self, success: bool) -> None:
        """Called once the episode has ended. A light press can count while the grasp point
        is still above ``LOW_M``; such a successful episode's moment is where the hand
        ended, on the button it pressed, not "never"."""
        if self.task == "light" and success and self.point is None:
            self.point = np.asarray(self.env.world.grasp_pose()[0][:2])

    @property
    def outcome(self) -> str:
        return classify(self.point, self.target[:2], self.other[:2], self.near)

    @property
    def to_target_m(self) -> float:
        return self._to(self.target)

    @property
    def to_other_m(self) -> float:
        return self._to(self.other)

    @property
    def chose(self) -> str:
        """The nearer of the two objects at the moment ('' if there was none)."""
        if self.point is None:
            return ""
        return self.names[0] if self.to_target_m <= self.to_other_m else self.names[1]

    def _to(self, pose) -> float:
        return np.nan if self.point is None else float(np.linalg.norm(self.point - pose[:2]))


def rollout(env: SimEnv, runner: PolicyRunner, split: str, seed: int, near: float) -> dict:
    task = runner.meta.task
    scenario = sample_scenario(task, split, seed)
    obs = env.reset(scenario)
    runner.reset()
    world = env.world
    moment = Moment(env, scenario, near)
    marked_ids = [world.objects[n] for n in scenario.marked]
    camera = static_camera_pose()
    supervised = runner.meta.method in ("civil", "explicit")
    errors: list[list[float]] = [[] for _ in scenario.marked]
    gripper = Gripper(bool(scenario.in_gripper))
    for _ in range(MAX_STEPS):
        static = runner.encode_static(obs.static)
        if supervised:
            poses = [world.object_pose(n) for n in scenario.marked]
            truth = marker_readings(poses, visible(obs.static_seg, marked_ids), camera)
            for i, row in enumerate(truth.reshape(-1, 6)):
                if not np.isnan(row).any():
                    errors[i].append(
                        float(np.linalg.norm(static.markers[6 * i : 6 * i + 3] - row[:3]))
                    )
        runner.push(obs.state, static, runner.encode_ego(obs.ego))
        a = runner.act()
        was = gripper.closed
        closed = gripper.update(float(a[7]))
        moment.watch(was, closed)
        env.step(np.append(a[:7], float(closed)))
        obs = env.observe()
        if env.success() or env.failed:
            break
    moment.end(bool(env.success()))
    toy = next(o for o in scenario.scene.objects if o.name == "toy block")
    toy_says_on = tuple(toy.rgba) == TOY_ON_RGBA
    return {
        "seed": seed,
        "seen": scenario.seen,
        "light_on": scenario.light_on,
        "success": bool(env.success()),
        "outcome": moment.outcome,
        "chose": moment.chose,
        "toy_contradicts": toy_says_on != scenario.light_on,
        "target": scenario.target,
        "to_target_m": moment.to_target_m,
        "to_other_m": moment.to_other_m,
        "release_height_m": moment.height,  # stack: above its place on the target
        "marker_error_m": [float(np.median(e)) if e else np.nan for e in errors],
    }


def summarise(rows: list[dict]) -> dict:
    n = len(rows)
    out: dict = {f"went_{k}": sum(r["outcome"] == k for r in rows) / n for k in OUTCOMES}
    out["success_rate"] = sum(r["success"] for r in rows) / n
    chose = [r for r in rows if r["chose"]]
    out["chose_target"] = sum(r["chose"] == r["target"] for r in chose) / max(1, len(chose))
    torn = [r for r in chose if r["toy_contradicts"]]
    out["follows_toy"] = (
        sum(r["chose"] != r["target"] for r in torn) / len(torn) if torn else float("nan")
    )
    out["toy_contradicts"] = len(torn)
    for k in ("target", "other"):
        d = [r[f"to_{k}_m"] for r in rows if np.isfinite(r[f"to_{k}_m"])]
        out[f"to_{k}_mm_median"] = 1000 * float(np.median(d)) if d else float("nan")
    for i in range(2):
        e = [r["marker_error_m"][i] for r in rows if np.isfinite(r["marker_error_m"][i])]
        out[f"marker{i}_error_mm_median"] = 1000 * float(np.median(e)) if e else float("nan")
    out["episodes"] = n
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m civil.analysis.outcomes", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("models", type=Path, nargs="+")
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=500000, help="first scenario seed")
    p.add_argument(
        "--near", type=float, default=NEAR_M, help="m within which a point is at an object"
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    runners = {str(m): PolicyRunner(m) for m in args.models}
    for name, r in runners.items():
        if r.meta.task not in TASKS:
            p.error(f"{name}: a {r.meta.task} model; this measures {' and '.join(TASKS)}")
    env = SimEnv(render=True)
    results = {}
    try:
        for name, runner in runners.items():
            rows = [
                rollout(env, runner, args.split, args.seed + i, args.near)
                for i in range(args.episodes)
            ]
            results[name] = summarise(rows)
    finally:
        env.close()
    if args.json:
        print(json.dumps(results))
        return 0
    cols = [
        "success_rate",
        *(f"went_{k}" for k in OUTCOMES),
        "chose_target",
        "follows_toy",
        "toy_contradicts",
        "to_target_mm_median",
        "to_other_mm_median",
        "marker0_error_mm_median",
        "marker1_error_mm_median",
    ]
    print("| model | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for name, s in results.items():
        print(f"| {name} | " + " | ".join(f"{s[c]:.2f}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
