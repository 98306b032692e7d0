"""Human-style teleoperation scripts: what a person at the keys would do for the
simulator's pick scenarios, with a person's imprecision, as a ``civil-record --teleop
script:FILE`` input.

    python -m civil.record.script_expert --task pick --seed S --episodes N --out FILE.jsonl
                                         [--noise-m 0.01] [--noise-seed K]

For each of the scenarios S, S+1, ... (the train split, as ``civil-record --seed S``
records them) the script starts an episode, moves the grasp point from the home pose over
the red block while turning the hand to the block's faces, descends, closes the gripper,
lifts and ends the episode with ``keep`` (saved if the block was lifted, dropped if not;
either way the next start records the next scenario). It plays open loop, as a person who
does not look twice: where it aims is the block's true position plus the person's error
(Gaussian, ``--noise-m`` in the table's plane, a third of it in height, 0.08 rad in yaw
per ``--noise-m`` of 0.01), each move at its own speed (0.05-0.10 m/s, the keyboard
teleop's 0.08 in between), with a wobble across the path that leaves its end where it was
aimed, and a pause of 0.2-0.8 s between moves. ``--noise-m 0`` is a steady hand.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from civil.record.kinematics import flange_from_hand, flange_pose, grasp_point

ABOVE_Z = 0.13  # m, the grasp point over the block before descending
GRASP_Z = 0.022  # m, the grasp point at the block's middle
LIFT_Z = 0.25  # m
SPEEDS = (0.05, 0.10)  # m/s, each move's speed drawn between
PAUSES = (0.2, 0.8)  # s between moves
CLOSE_S = 1.0  # s the gripper is given to close before the lift
HOLD_S = 1.0  # s holding the block up before the episode ends
WOBBLE = 0.2  # of the speed, across the path, in pieces of
WOBBLE_S = 0.3  # s
YAW_RATE = 0.4  # rad/s at most while moving over the block
YAW_NOISE_PER_M = 8.0  # rad of yaw error per m of --noise-m
START_S = 0.5  # s after the start key before the first move


def _hand_yaw(q: np.ndarray) -> float:
    """The hand's yaw about the base's z axis (rad), as the simulator's grasp pose has it."""
    rot = (flange_pose(q) @ flange_from_hand())[:3, :3]
    return math.atan2(rot[1, 0], rot[0, 0])


class _Script:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.t = 0.0
        self.lines: list[dict] = []

    def at(self, **what: object) -> None:
        self.lines.append({"t": round(self.t, 4), **what})

    def pause(self, seconds: float, gripper: int) -> None:
        self.at(twist=[0.0] * 6, gripper=gripper)
        self.t += seconds

    def move(self, start: np.ndarray, end: np.ndarray, yaw: float, gripper: int) -> None:
        """From ``start`` to ``end`` (m) at a drawn speed, turning ``yaw`` (rad) on the way,
        in pieces whose sideways wobble sums to nothing."""
        delta = end - start
        dist = float(np.linalg.norm(delta))
        speed = float(self.rng.uniform(*SPEEDS))
        duration = max(dist / speed, abs(yaw) / YAW_RATE, WOBBLE_S)
        n = max(1, round(duration / WOBBLE_S))
        piece = duration / n
        v = delta / duration
        side = np.cross(delta / dist, [0.0, 0.0, 1.0]) if dist > 1e-6 else np.zeros(3)
        if np.linalg.norm(side) < 1e-6:  # a vertical move wobbles in x
            side = np.array([1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        wobble = self.rng.normal(0.0, WOBBLE * speed, n) if n > 1 else np.zeros(1)
        wobble -= wobble.mean()
        for w in wobble:
            lin = v + w * side
            self.at(twist=[*map(float, lin), 0.0, 0.0, yaw / duration], gripper=gripper)
            self.t += piece


def pick_script(
    scenarios: list, noise_m: float, rng: np.random.Generator, home_q: tuple[float, ...]
) -> list[dict]:
    """The JSON lines of a session over ``scenarios`` (civil.sim_robot.tasks.Scenario, pick),
    each episode from the home pose ``home_q``."""
    from civil.sim_robot.expert import grasp_yaw, wrap_angle  # noqa: PLC0415

    s = _Script(rng)
    q = np.asarray(home_q, float)
    home, home_yaw = grasp_point(q), _hand_yaw(q)
    for sc in scenarios:
        block = next(o for o in sc.scene.objects if o.name == sc.target)
        aim = np.array([*block.position[:2], 0.0]) + np.append(rng.normal(0, noise_m, 2), 0.0)
        turn = wrap_angle(grasp_yaw(block.yaw, home_yaw) - home_yaw)  # the nearer faces
        yaw = home_yaw + turn + rng.normal(0, YAW_NOISE_PER_M * noise_m)
        grasp_z = GRASP_Z + rng.normal(0, noise_m / 3)
        above = np.array([aim[0], aim[1], ABOVE_Z])
        low = np.array([aim[0], aim[1], grasp_z])
        high = np.array([aim[0], aim[1], LIFT_Z])
        s.at(key="start")
        s.t += START_S
        s.move(home, above, yaw - home_yaw, gripper=0)
        s.pause(float(rng.uniform(*PAUSES)), gripper=0)
        s.move(above, low, 0.0, gripper=0)
        s.pause(float(rng.uniform(*PAUSES)), gripper=0)
        s.pause(CLOSE_S, gripper=1)
        s.move(low, high, 0.0, gripper=1)
        s.pause(HOLD_S, gripper=1)
        s.at(key="keep")
        s.t += 0.1
    s.at(key="quit")
    return s.lines


def main(argv: list[str] | None = None) -> int:
    from civil.sim_robot.tasks import sample_scenario  # noqa: PLC0415
    from civil.sim_robot.world import HOME_Q  # noqa: PLC0415

    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--task", default="pick", choices=["pick"])
    p.add_argument("--seed", type=int, default=0, help="first scenario seed (civil-record --seed)")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--noise-m", type=float, default=0.01, help="the person's aim error (m)")
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.episodes < 1 or args.seed < 0 or not 0 <= args.noise_m <= 0.05:
        print(
            "script_expert: --episodes must be >= 1, --seed >= 0, --noise-m in [0, 0.05]",
            file=sys.stderr,
        )
        return 2
    scenarios = [
        sample_scenario(args.task, "train", seed)
        for seed in range(args.seed, args.seed + args.episodes)
    ]
    lines = pick_script(scenarios, args.noise_m, np.random.default_rng(args.noise_seed), HOME_Q)
    args.out.write_text("".join(json.dumps(line) + "\n" for line in lines))
    print(f"{args.out}: {args.episodes} episodes, {lines[-1]['t']:.0f} s of teleop")
    return 0


if __name__ == "__main__":
    sys.exit(main())
