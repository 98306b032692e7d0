"""A PyBullet world with the Franka Panda, a table and a scene's objects.

The physics client and the render client build the same world through this module; the
render client then mirrors the physics client's poses (see ``renderer.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
import pybullet_data

from civil.runtime.limits import FRANKA, N_JOINTS
from civil.sim_robot.scene import ObjectSpec, Scene

ARM_JOINTS = tuple(range(N_JOINTS))  # panda_joint1..7 in pybullet_data's panda.urdf
FINGER_JOINTS = (9, 10)
HAND_LINK = 8  # panda_hand
GRASP_LINK = 11  # panda_grasptarget, between the fingertips
FINGER_OPEN_M = 0.04  # per finger
HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)  # rad, Franka's "ready" pose
ARM_TORQUE_NM = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
FINGER_FORCE_N = 40.0
TABLE_TOP_Z = 0.0  # m; the robot base stands on the table top
TABLE_CENTER = (0.55, 0.0)
TABLE_HALF = (0.45, 0.6, 0.02)
PHYSICS_HZ = 240.0


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera. Poses in the world frame (m); ``fov_deg`` is vertical."""

    name: str
    width: int
    height: int
    fov_deg: float
    near: float = 0.01
    far: float = 3.0

    def intrinsics(self) -> np.ndarray:
        """3x3 camera matrix K in pixels (OpenCV convention)."""
        fy = 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2)
        fx = fy  # square pixels
        return np.array([[fx, 0.0, self.width / 2], [0.0, fy, self.height / 2], [0.0, 0.0, 1.0]])

    def projection(self) -> list[float]:
        return pb.computeProjectionMatrixFOV(
            self.fov_deg, self.width / self.height, self.near, self.far
        )


STATIC_CAMERA = CameraSpec("static", 200, 200, fov_deg=52.0)
EGO_CAMERA = CameraSpec("ego", 84, 84, fov_deg=75.0)
# The static camera stands across the table from the robot and looks back at it.
STATIC_EYE = (0.98, 0.0, 0.72)
STATIC_TARGET = (0.36, 0.0, 0.02)
STATIC_UP = (0.0, 0.0, 1.0)
# The egocentric camera sits on the hand, 5 cm off the approach axis, looking along it.
EGO_OFFSET = (0.05, 0.0, 0.03)  # m, in the hand frame


def hand_from_ego_camera() -> np.ndarray:
    """4x4 hand-from-camera transform of the hand camera (OpenCV axes): its mount, what
    :meth:`World.ego_camera_pose` composes with the hand's pose."""
    eye = np.asarray(EGO_OFFSET, dtype=float)
    return look_at(tuple(eye), tuple(eye + np.array([0.0, 0.0, 1.0])), (1.0, 0.0, 0.0))


def look_at(eye: tuple, target: tuple, up: tuple) -> np.ndarray:
    """4x4 world-from-camera transform, camera axes in OpenCV convention
    (x right, y down, z forward)."""
    eye_v, target_v, up_v = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target_v - eye_v
    z /= np.linalg.norm(z)
    x = np.cross(z, up_v)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye_v
    return pose


def static_camera_pose() -> np.ndarray:
    return look_at(STATIC_EYE, STATIC_TARGET, STATIC_UP)


@dataclass
class World:
    """Handles into one PyBullet client's copy of the world."""

    client: int
    robot: int
    table: int
    objects: dict[str, int] = field(default_factory=dict)
    scene: Scene = field(default_factory=Scene)

    # ------------------------------------------------------------ building

    @classmethod
    def create(cls, client: int, scene: Scene, with_dynamics: bool = True) -> World:
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
        pb.setGravity(0, 0, -9.81, physicsClientId=client)
        pb.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=client)
        pb.loadURDF("plane.urdf", (0, 0, -0.7), physicsClientId=client)
        table = _box(
            client,
            half=TABLE_HALF,
            position=(TABLE_CENTER[0], TABLE_CENTER[1], TABLE_TOP_Z - TABLE_HALF[2]),
            rgba=(0.72, 0.58, 0.42, 1.0),
            mass=0.0,
        )
        robot = pb.loadURDF(
            "franka_panda/panda.urdf",
            (0, 0, TABLE_TOP_Z),
            useFixedBase=True,
            flags=pb.URDF_USE_SELF_COLLISION if with_dynamics else 0,
            physicsClientId=client,
        )
        world = cls(client=client, robot=robot, table=table)
        world.load_scene(scene)
        world.reset_arm(HOME_Q, gripper_open=True)
        return world

    def load_scene(self, scene: Scene) -> None:
        for body in self.objects.values():
            pb.removeBody(body, physicsClientId=self.client)
        self.objects = {o.name: _make_object(self.client, o) for o in scene.objects}
        self.scene = scene

    def reset_arm(self, q: tuple[float, ...], gripper_open: bool) -> None:
        for j, qj in zip(ARM_JOINTS, q, strict=True):
            pb.resetJointState(self.robot, j, qj, 0.0, physicsClientId=self.client)
        width = FINGER_OPEN_M if gripper_open else 0.0
        for j in FINGER_JOINTS:
            pb.resetJointState(self.robot, j, width, 0.0, physicsClientId=self.client)

    # ------------------------------------------------------------ acting

    def command(self, velocity: np.ndarray, gripper_closed: bool) -> None:
        """Set the arm's velocity motors (rad/s) and the fingers' position target."""
        pb.setJointMotorControlArray(
            self.robot,
            ARM_JOINTS,
            pb.VELOCITY_CONTROL,
            targetVelocities=np.asarray(velocity, dtype=float).tolist(),
            forces=ARM_TORQUE_NM,
            physicsClientId=self.client,
        )
        width = 0.0 if gripper_closed else FINGER_OPEN_M
        pb.setJointMotorControlArray(
            self.robot,
            FINGER_JOINTS,
            pb.POSITION_CONTROL,
            targetPositions=[width, width],
            forces=[FINGER_FORCE_N, FINGER_FORCE_N],
            physicsClientId=self.client,
        )

    def step(self) -> None:
        pb.stepSimulation(physicsClientId=self.client)

    def inverse_kinematics(self, position: np.ndarray, yaw: float) -> np.ndarray:
        """Arm joint positions (rad) that put the grasp point at ``position`` (m) with the
        gripper pointing down, rotated ``yaw`` rad about world z; within the Franka limits."""
        lower = [*list(FRANKA.q_min), 0.0, 0.0]
        upper = [*list(FRANKA.q_max), FINGER_OPEN_M, FINGER_OPEN_M]
        rest = [*list(HOME_Q), FINGER_OPEN_M, FINGER_OPEN_M]
        rest[6] = HOME_Q[6] + yaw  # turn the wrist, not the shoulder
        sol = pb.calculateInverseKinematics(
            self.robot,
            GRASP_LINK,
            np.asarray(position, dtype=float).tolist(),
            pb.getQuaternionFromEuler((math.pi, 0.0, yaw)),
            lowerLimits=lower,
            upperLimits=upper,
            jointRanges=[u - lo for u, lo in zip(upper, lower, strict=True)],
            restPoses=rest,
            maxNumIterations=100,
            residualThreshold=1e-5,
            physicsClientId=self.client,
        )
        return np.clip(np.asarray(sol[:N_JOINTS]), FRANKA.q_min, FRANKA.q_max)

    # ------------------------------------------------------------ reading

    def grasp_pose(self) -> tuple[np.ndarray, float]:
        """Grasp point position (m) and the gripper's yaw about world z (rad)."""
        pos, rot = self.link_pose(GRASP_LINK)
        return pos, math.atan2(rot[1, 0], rot[0, 0])

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (m) and 3x3 rotation of a scene object."""
        pos, orn = pb.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.client)
        rot = np.asarray(pb.getMatrixFromQuaternion(orn), dtype=float).reshape(3, 3)
        return np.asarray(pos, dtype=float), rot

    def in_contact(self, name: str, link: int) -> bool:
        """Whether a scene object touches the given robot link."""
        return bool(
            pb.getContactPoints(
                self.objects[name], self.robot, -1, link, physicsClientId=self.client
            )
        )

    def touching(self, a: str, b: str) -> bool:
        return bool(
            pb.getContactPoints(self.objects[a], self.objects[b], physicsClientId=self.client)
        )

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Arm positions (rad), velocities (rad/s), gripper width (m)."""
        states = pb.getJointStates(
            self.robot, ARM_JOINTS + FINGER_JOINTS, physicsClientId=self.client
        )
        q = np.array([s[0] for s in states[:N_JOINTS]])
        dq = np.array([s[1] for s in states[:N_JOINTS]])
        width = float(states[N_JOINTS][0] + states[N_JOINTS + 1][0])
        return q, dq, width

    def poses(self) -> np.ndarray:
        """Flat snapshot: 9 robot joint positions, then 7 numbers (xyz, quaternion xyzw)
        per scene object in scene order. The render client applies it with ``apply``."""
        states = pb.getJointStates(
            self.robot, ARM_JOINTS + FINGER_JOINTS, physicsClientId=self.client
        )
        out = [s[0] for s in states]
        for body in self.objects.values():
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
            out.extend(pos)
            out.extend(orn)
        return np.asarray(out, dtype=np.float64)

    def apply(self, snapshot: np.ndarray) -> None:
        joints = ARM_JOINTS + FINGER_JOINTS
        for j, qj in zip(joints, snapshot[: len(joints)], strict=True):
            pb.resetJointState(self.robot, j, float(qj), physicsClientId=self.client)
        rest = snapshot[len(joints) :].reshape(-1, 7)
        for body, pose in zip(self.objects.values(), rest, strict=True):
            pb.resetBasePositionAndOrientation(
                body, pose[:3], pose[3:], physicsClientId=self.client
            )

    def link_pose(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        """World position (m) and 3x3 rotation of a robot link frame."""
        st = pb.getLinkState(
            self.robot, link, computeForwardKinematics=True, physicsClientId=self.client
        )
        rot = np.asarray(pb.getMatrixFromQuaternion(st[5]), dtype=float).reshape(3, 3)
        return np.asarray(st[4], dtype=float), rot

    def ego_camera_pose(self) -> np.ndarray:
        """4x4 world-from-camera transform of the hand camera (OpenCV axes)."""
        pos, rot = self.link_pose(HAND_LINK)
        eye = pos + rot @ np.asarray(EGO_OFFSET)
        forward = rot[:, 2]
        return look_at(tuple(eye), tuple(eye + forward), tuple(rot[:, 0]))

    # ------------------------------------------------------------ rendering

    def render(self, camera: CameraSpec, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB (H, W, 3) uint8 and segmentation (H, W) int32 (body unique ids, -1 = none)
        from a camera at ``pose`` (world-from-camera, OpenCV axes)."""
        eye = pose[:3, 3]
        forward = pose[:3, 2]
        up = -pose[:3, 1]
        view = pb.computeViewMatrix(tuple(eye), tuple(eye + forward), tuple(up))
        _, _, rgba, _, seg = pb.getCameraImage(
            camera.width,
            camera.height,
            viewMatrix=view,
            projectionMatrix=camera.projection(),
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=self.client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)
        seg = np.asarray(seg, dtype=np.int32).reshape(camera.height, camera.width)
        body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        return np.ascontiguousarray(rgba[:, :, :3]), body


def _box(
    client: int, half: tuple, position: tuple, rgba: tuple, mass: float, yaw: float = 0.0
) -> int:
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = pb.createVisualShape(
        pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=client
    )
    return pb.createMultiBody(
        mass,
        col,
        vis,
        position,
        pb.getQuaternionFromEuler((0, 0, yaw)),
        physicsClientId=client,
    )


def _make_object(client: int, spec: ObjectSpec) -> int:
    if spec.shape == "box":
        body = _box(
            client, tuple(s / 2 for s in spec.size), spec.position, spec.rgba, spec.mass, spec.yaw
        )
    else:
        radius = spec.size[0] / 2
        if spec.shape == "sphere":
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=client)
            vis = pb.createVisualShape(
                pb.GEOM_SPHERE, radius=radius, rgbaColor=spec.rgba, physicsClientId=client
            )
        else:
            col = pb.createCollisionShape(
                pb.GEOM_CYLINDER, radius=radius, height=spec.size[2], physicsClientId=client
            )
            vis = pb.createVisualShape(
                pb.GEOM_CYLINDER,
                radius=radius,
                length=spec.size[2],
                rgbaColor=spec.rgba,
                physicsClientId=client,
            )
        body = pb.createMultiBody(
            spec.mass,
            col,
            vis,
            spec.position,
            pb.getQuaternionFromEuler((0, 0, spec.yaw)),
            physicsClientId=client,
        )
    pb.changeDynamics(body, -1, lateralFriction=1.0, spinningFriction=0.001, physicsClientId=client)
    return body
