"""The simulator in-process, stepped as fast as it computes (no real-time pacing): what
collection and the scripted experts use.

Actions are applied the way the robot applies them: each control step's joint-velocity
target is followed by a Ruckig velocity stream at the physics rate, under the Franka
limits, exactly as the driver does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

from civil.runtime.limits import N_JOINTS
from civil.runtime.smoothing import VelocityTracker
from civil.sim_robot.scene import Scene
from civil.sim_robot.tasks import Scenario, SuccessDetector, place_scenario
from civil.sim_robot.world import (
    EGO_CAMERA,
    FINGER_JOINTS,
    PHYSICS_HZ,
    STATIC_CAMERA,
    World,
    static_camera_pose,
)

ACTION_DIM = N_JOINTS + 1  # 7 joint velocities (rad/s) + gripper command (0 open, 1 closed)
STATE_DIM = N_JOINTS + 1  # 7 joint positions (rad) + gripper width (m)


@dataclass(frozen=True)
class Observation:
    static: np.ndarray  # (200, 200, 3) uint8
    ego: np.ndarray  # (84, 84, 3) uint8
    static_seg: np.ndarray  # (200, 200) int32 PyBullet body id per pixel, -1 for none
    ego_seg: np.ndarray  # (84, 84) int32
    static_pose: np.ndarray  # (4, 4) world-from-camera
    ego_pose: np.ndarray  # (4, 4)
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad/s
    gripper_width: float  # m

    @property
    def state(self) -> np.ndarray:
        """x: 7 joint positions (rad) and the gripper width (m)."""
        return np.append(self.q, self.gripper_width).astype(np.float32)


class SimEnv:
    """One PyBullet DIRECT client running scenarios at the control rate."""

    def __init__(self, control_hz: float = 10.0, render: bool = True) -> None:
        if PHYSICS_HZ % control_hz:
            raise ValueError(f"control_hz must divide {PHYSICS_HZ}, got {control_hz}")
        self.control_hz = control_hz
        self.render = render
        self.substeps = int(PHYSICS_HZ // control_hz)
        self.client = pb.connect(pb.DIRECT)
        self.world = World.create(self.client, Scene())
        for j in FINGER_JOINTS:
            pb.changeDynamics(self.world.robot, j, lateralFriction=1.5, physicsClientId=self.client)
        self.tracker = VelocityTracker(1.0 / PHYSICS_HZ)
        self.scenario: Scenario | None = None
        self.detector: SuccessDetector | None = None
        self._gripper_closed = False
        self._static_pose = static_camera_pose()

    def reset(self, scenario: Scenario) -> Observation:
        place_scenario(self.world, scenario)
        self.tracker.reset(np.zeros(N_JOINTS))
        self.scenario = scenario
        self.detector = SuccessDetector(scenario)
        self._gripper_closed = bool(scenario.in_gripper)
        return self.observe()

    def observe(self) -> Observation:
        q, dq, width = self.world.joint_state()
        ego_pose = self.world.ego_camera_pose()
        if self.render:
            static, static_seg = self.world.render(STATIC_CAMERA, self._static_pose)
            ego, ego_seg = self.world.render(EGO_CAMERA, ego_pose)
        else:
            static = np.zeros((STATIC_CAMERA.height, STATIC_CAMERA.width, 3), np.uint8)
            ego = np.zeros((EGO_CAMERA.height, EGO_CAMERA.width, 3), np.uint8)
            static_seg = np.full(static.shape[:2], -1, np.int32)
            ego_seg = np.full(ego.shape[:2], -1, np.int32)
        return Observation(
            static, ego, static_seg, ego_seg, self._static_pose, ego_pose, q, dq, width
        )

    def step(self, action: np.ndarray) -> None:
        """Apply one action for one control period."""
        action = np.asarray(action, dtype=float)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be {ACTION_DIM} finite numbers, got {action}")
        self._gripper_closed = action[N_JOINTS] > 0.5
        for _ in range(self.substeps):
            q, _, _ = self.world.joint_state()
            v = self.tracker.step(action[:N_JOINTS], q).velocity
            self.world.command(v, self._gripper_closed)
            self.world.step()

    def success(self) -> bool:
        assert self.detector is not None, "reset() first"
        return self.detector.update(self.world)

    @property
    def failed(self) -> bool:
        return self.detector is not None and self.detector.failed

    def close(self) -> None:
        pb.disconnect(self.client)
