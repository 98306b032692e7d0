"""Does a pick policy follow the distractor? Where exported models close the gripper on
test scenarios, and how well their explicit features locate the block there.

    python -m civil.analysis.distractor MODEL_DIR [MODEL_DIR ...] [--episodes 30] [--seed 500000]
                                        [--true-explicit] [--json]

On the test split the green block is no longer 10 cm beside the red one (+x in every
training scene). A policy confused by the correlation closes near the green block, or
10 cm from the red one, instead of on the red one; one that finds the target by colour
alone may close on the red ball. Per model it counts where the gripper first closed low
enough to grasp (grasp point under 6 cm): within 3 cm (horizontally) of the red block, of
the green block, of the spot the training correlation points to (red + 10 cm in x), of
the red ball, elsewhere, or never; the median distance of that point from the red and the
green block; and, for methods that supervise the explicit features
(civil, explicit), their median error against the ground-truth block position on the
frames where the block is in view.

``--true-explicit`` (civil and explicit models) feeds the policy the block's true pose in
place of the encoder's explicit features (held at the last reading while the block is out
of view): how much of a model's failure is its encoders' error in locating the block.

Runs the exported ONNX models in-process with the simulator (SimEnv), the same
onnxruntime sessions as the runtime, but not the robot loop: it asks where the policy
goes, not how the loop runs (that is ``civil-eval``). Same scenarios for every model.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from civil.dataset.annotate import marker_readings, visible
from civil.runtime.controller import Gripper
from civil.runtime.policy import PolicyRunner
from civil.sim_robot.env import SimEnv
from civil.sim_robot.tasks import PICK_OFFSET, sample_scenario
from civil.sim_robot.world import static_camera_pose

NEAR_M = 0.03
GRASP_HEIGHT_M = 0.06  # a close with the grasp point higher than this is not a grasp
MAX_STEPS = 200  # 20 s at 10 Hz, the runtime's episode limit
OUTCOMES = ("red", "green", "red+offset", "ball", "elsewhere", "never")


def classify(
    close_xy: np.ndarray | None,
    red: np.ndarray,
    green: np.ndarray,
    ball: np.ndarray | None = None,
) -> str:
    """Where the gripper first closed, by the nearest of the spots within NEAR_M."""
    if close_xy is None:
        return "never"
    spots = {"red": red, "green": green, "red+offset": red + np.asarray(PICK_OFFSET)}
    if ball is not None:
        spots["ball"] = ball
    name, dist = min(
        ((k, float(np.linalg.norm(close_xy - v))) for k, v in spots.items()), key=lambda kv: kv[1]
    )
    return name if dist <= NEAR_M else "elsewhere"


def _dist(a: np.ndarray | None, b: np.ndarray) -> float:
    return float("nan") if a is None else float(np.linalg.norm(a - b))


def rollout(env: SimEnv, runner: PolicyRunner, seed: int, true_explicit: bool = False) -> dict:
    scenario = sample_scenario("pick", "test", seed)
    obs = env.reset(scenario)
    runner.reset()
    block = env.world.objects[scenario.target]
    red = np.asarray(env.world.object_pose("red block")[0][:2])
    green = np.asarray(env.world.object_pose("green block")[0][:2])
    ball = (
        np.asarray(env.world.object_pose("red ball")[0][:2])
        if "red ball" in env.world.objects
        else None
    )
    camera = static_camera_pose()
    supervised = runner.meta.method in ("civil", "explicit")
    gripper, close_xy, errors = Gripper(), None, []
    norm = {k: np.asarray(v) for k, v in runner.meta.common["normalisation"].items()}
    held = None  # the last true reading, normalised
    for _ in range(MAX_STEPS):
        static = runner.encode_static(obs.static)
        truth = marker_readings(
            [env.world.object_pose(scenario.target)], visible(obs.static_seg, [block]), camera
        )
        if supervised and not np.isnan(truth).any():
            errors.append(float(np.linalg.norm(static.markers[:3] - truth[:3])))
            held = ((truth - norm["marker_mean"]) / norm["marker_std"]).astype(np.float32)
        if true_explicit and held is not None:
            static = replace(static, explicit=held)
        runner.push(obs.state, static, runner.encode_ego(obs.ego))
        a = runner.act()
        was = gripper.closed
        closed = gripper.update(float(a[7]))
        hand = env.world.grasp_pose()[0]
        if closed and not was and close_xy is None and hand[2] < GRASP_HEIGHT_M:
            close_xy = np.asarray(hand[:2])
        env.step(np.append(a[:7], float(closed)))
        obs = env.observe()
        if env.success() or env.failed:
            break
    return {
        "seed": seed,
        "seen": scenario.seen,
        "success": bool(env.success()),
        "closed_at": classify(close_xy, red, green, ball),
        "close_to_red_m": _dist(close_xy, red),
        "close_to_green_m": _dist(close_xy, green),
        "red_xy": red.tolist(),
        "close_xy": None if close_xy is None else close_xy.tolist(),
        "marker_error_m": float(np.median(errors)) if errors else float("nan"),
    }


def summarise(rows: list[dict]) -> dict:
    n = len(rows)
    out = {f"closed_{k}": sum(r["closed_at"] == k for r in rows) / n for k in OUTCOMES}
    out["success_rate"] = sum(r["success"] for r in rows) / n
    for k in ("red", "green"):
        d = [r[f"close_to_{k}_m"] for r in rows if np.isfinite(r[f"close_to_{k}_m"])]
        out[f"close_to_{k}_mm_median"] = 1000 * float(np.median(d)) if d else float("nan")
    errs = [r["marker_error_m"] for r in rows if np.isfinite(r["marker_error_m"])]
    out["marker_error_mm_median"] = 1000 * float(np.median(errs)) if errs else float("nan")
    out["episodes"] = n
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m civil.analysis.distractor", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("models", type=Path, nargs="+")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=500000, help="first test-scenario seed")
    p.add_argument(
        "--true-explicit",
        action="store_true",
        help="feed the policy the true block pose instead of the encoder's explicit features",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    runners = {str(m): PolicyRunner(m) for m in args.models}
    for name, r in runners.items():
        if r.meta.task != "pick":
            p.error(f"{name}: a {r.meta.task} model; this measures pick")
        if args.true_explicit and r.meta.method not in ("civil", "explicit"):
            p.error(f"{name}: a {r.meta.method} model has no explicit features to replace")
    env = SimEnv(render=True)
    results = {}
    try:
        for name, runner in runners.items():
            rows = [
                rollout(env, runner, args.seed + i, args.true_explicit)
                for i in range(args.episodes)
            ]
            results[name] = {"summary": summarise(rows), "episodes": rows}
    finally:
        env.close()
    if args.json:
        print(json.dumps(results))  # per model: the summary and every episode
        return 0
    cols = [
        "success_rate",
        *(f"closed_{k}" for k in OUTCOMES),
        "close_to_red_mm_median",
        "close_to_green_mm_median",
        "marker_error_mm_median",
    ]
    print("| model | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for name, res in results.items():
        s = res["summary"]
        print(f"| {name} | " + " | ".join(f"{s[c]:.2f}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
