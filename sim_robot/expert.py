"""Scripted experts: joint-velocity actions at the control rate, as a teleoperator gives.

Each expert walks through Cartesian waypoints of the grasp point (gripper pointing down).
Every control step it moves a carrot toward the current waypoint at a bounded Cartesian
speed, solves inverse kinematics for it, and commands the joint velocities that reach it
in one control period, capped below the Franka velocity limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from civil.runtime.limits import FRANKA, N_JOINTS
from civil.sim_robot.tasks import BLOCK, BUTTON_HEIGHT, Scenario
from civil.sim_robot.world import World

CART_SPEED = 0.25  # m/s of the carrot
YAW_SPEED = 1.5  # rad/s
JOINT_SPEED_CAP = 0.7  # fraction of dq_max an expert ever commands
REACHED_M = 0.006
REACHED_RAD = 0.04


@dataclass(frozen=True)
class Waypoint:
    position: tuple[float, float, float]  # m, grasp point, world frame
    yaw: float  # rad
    gripper: float  # 0 open, 1 closed
    wait_steps: int = 0  # control steps to stay once reached (gripper motions)
    max_steps: int = 60  # give up on the waypoint after this many steps


def grasp_yaw(object_yaw: float, current_yaw: float) -> float:
    """The object's yaw modulo a quarter turn, closest to the gripper's current yaw."""
    candidates = [object_yaw + k * math.pi / 2 for k in range(-4, 5)]
    return min(candidates, key=lambda y: abs(wrap_angle(y - current_yaw)))


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _yaw_of(world: World, name: str) -> float:
    _, rot = world.object_pose(name)
    return math.atan2(rot[1, 0], rot[0, 0])


def plan(world: World, scenario: Scenario) -> list[Waypoint]:
    """Waypoints for the scenario from the simulator's current ground truth."""
    _, yaw_now = world.grasp_pose()
    target, _ = world.object_pose(scenario.target)
    x, y = float(target[0]), float(target[1])
    if scenario.task == "pick":
        yaw = grasp_yaw(_yaw_of(world, scenario.target), yaw_now)
        return [
            Waypoint((x, y, 0.13), yaw, 0.0),
            Waypoint((x, y, 0.022), yaw, 0.0),
            Waypoint((x, y, 0.022), yaw, 1.0, wait_steps=6),
            Waypoint((x, y, 0.25), yaw, 1.0, wait_steps=100),
        ]
    if scenario.task == "light":
        return [
            Waypoint((x, y, 0.12), yaw_now, 1.0),
            Waypoint((x, y, BUTTON_HEIGHT + 0.012), yaw_now, 1.0, wait_steps=100),
        ]
    yaw = grasp_yaw(_yaw_of(world, scenario.target), yaw_now)
    top = float(target[2]) + BLOCK / 2  # the target block's top face
    return [
        Waypoint((x, y, top + BLOCK / 2 + 0.08), yaw, 1.0),
        Waypoint((x, y, top + BLOCK / 2 + 0.008), yaw, 1.0),
        Waypoint((x, y, top + BLOCK / 2 + 0.008), yaw, 0.0, wait_steps=6),
        Waypoint((x, y, top + 0.15), yaw, 0.0, wait_steps=100),
    ]


class ScriptedExpert:
    """Gives one action per control step for a scenario already loaded in ``world``."""

    def __init__(self, world: World, scenario: Scenario, control_hz: float = 10.0) -> None:
        self.world = world
        self.dt = 1.0 / control_hz
        self.waypoints = plan(world, scenario)
        self.index = 0
        self._steps_on = 0
        self._waited = 0
        self._cap = FRANKA.dq_max * JOINT_SPEED_CAP
        self.distance = math.inf  # m from the grasp point to the current waypoint, last step

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def act(self) -> np.ndarray:
        """The action u: 7 joint velocities (rad/s) and the gripper command."""
        wp = self.waypoints[min(self.index, len(self.waypoints) - 1)]
        pos, yaw = self.world.grasp_pose()
        goal = np.asarray(wp.position)
        err = goal - pos
        self.distance = float(np.linalg.norm(err))
        yaw_err = wrap_angle(wp.yaw - yaw)
        reached = self.distance < REACHED_M and abs(yaw_err) < REACHED_RAD
        self._steps_on += 1
        if (reached or self._steps_on > wp.max_steps) and not self.done:
            self._waited += 1
            if self._waited > wp.wait_steps:
                self.index += 1
                self._steps_on = self._waited = 0
        step = CART_SPEED * self.dt
        dist = self.distance
        carrot = pos + (err if dist <= step else err * (step / dist))
        carrot_yaw = yaw + float(np.clip(yaw_err, -YAW_SPEED * self.dt, YAW_SPEED * self.dt))
        q, _, _ = self.world.joint_state()
        q_goal = self.world.inverse_kinematics(carrot, carrot_yaw)
        dq = np.clip((q_goal - q) / self.dt, -self._cap, self._cap)
        # A gripper motion holds the arm still.
        gripper_width = self.world.joint_state()[2]
        closing = wp.gripper > 0.5 and gripper_width > 0.012 and wp.wait_steps and self._waited
        if closing:
            dq = np.zeros(N_JOINTS)
        return np.append(dq, wp.gripper)
