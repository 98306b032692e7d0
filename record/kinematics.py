"""The Franka Panda's kinematics in numpy, for teleoperation: the grasp point, its
Jacobian and resolved rates (a twist of the grasp point -> joint velocities).

The recorder runs beside the robot and stays torch-free, so this is not the trainer's
torch module (``civil.trainer.kinematics``) but the same published parameters
(``civil.common.panda``). tests/record/test_kinematics.py checks them against PyBullet's
``calculateJacobian``.
"""

from __future__ import annotations

import math

import numpy as np

from civil.common.panda import DH as PANDA_DH
from civil.common.panda import FLANGE_D, GRASP_OFFSET, HAND_YAW_ON_FLANGE
from civil.runtime.limits import FRANKA, N_JOINTS, JointLimits

DH = np.array(PANDA_DH)
DAMPING = 0.05  # damped least squares: the joint speed stays bounded near singularities


def joint_frames(q: np.ndarray) -> np.ndarray:
    """(7,) joint positions (rad) -> (7, 4, 4) base-from-frame i; joint i turns about
    frame i's z axis through its origin. Craig: Rx(alpha) Tx(a) Rz(theta) Tz(d)."""
    frames = np.empty((N_JOINTS, 4, 4))
    pose = np.eye(4)
    for i, ((a, d, alpha), theta) in enumerate(zip(DH, q, strict=True)):
        ct, st = math.cos(theta), math.sin(theta)
        ca, sa = math.cos(alpha), math.sin(alpha)
        link = np.array(
            [
                [ct, -st, 0.0, a],
                [st * ca, ct * ca, -sa, -d * sa],
                [st * sa, ct * sa, ca, d * ca],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        pose = pose @ link
        frames[i] = pose
    return frames


def flange_pose(q: np.ndarray) -> np.ndarray:
    """(7,) rad -> (4, 4) base-from-flange: frame 7 moved ``FLANGE_D`` along its z axis
    (Franka's flange frame, where a hand camera's hand-eye calibration is given)."""
    pose = joint_frames(np.asarray(q, float))[-1].copy()
    pose[:3, 3] += pose[:3, 2] * FLANGE_D
    return pose


def flange_from_hand() -> np.ndarray:
    """4x4 flange-from-hand transform (``panda_link8`` from ``panda_hand``): the hand turned
    ``HAND_YAW_ON_FLANGE`` about the flange's z axis."""
    c, s = math.cos(HAND_YAW_ON_FLANGE), math.sin(HAND_YAW_ON_FLANGE)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    return pose


def grasp_point(q: np.ndarray) -> np.ndarray:
    """(7,) rad -> (3,) the grasp point in the robot's base frame, m."""
    tip = np.array([0.0, 0.0, FLANGE_D + GRASP_OFFSET, 1.0])
    return (joint_frames(np.asarray(q, float))[-1] @ tip)[:3]


def jacobian(q: np.ndarray) -> np.ndarray:
    """(7,) rad -> (6, 7): the grasp point's linear velocity (m/s, rows 0-2) and the
    hand's angular velocity (rad/s, rows 3-5) in the base frame per joint velocity."""
    frames = joint_frames(np.asarray(q, float))
    tip = (frames[-1] @ np.array([0.0, 0.0, FLANGE_D + GRASP_OFFSET, 1.0]))[:3]
    axes = frames[:, :3, 2]  # (7, 3)
    origins = frames[:, :3, 3]
    linear = np.cross(axes, tip - origins)
    return np.concatenate([linear, axes], axis=1).T


def resolved_rates(
    q: np.ndarray,
    twist: np.ndarray,
    limits: JointLimits = FRANKA,
    damping: float = DAMPING,
) -> np.ndarray:
    """Joint velocities (7,) rad/s that move the grasp point with ``twist`` (6,): linear
    m/s then angular rad/s, base frame. Damped least squares,
    dq = J^T (J J^T + damping^2 I)^-1 twist, then scaled down as a whole (the direction
    kept) where a joint would exceed its velocity limit."""
    twist = np.asarray(twist, float)
    if twist.shape != (6,) or not np.all(np.isfinite(twist)):
        raise ValueError(f"twist must be 6 finite numbers, got {twist}")
    j = jacobian(q)
    dq = j.T @ np.linalg.solve(j @ j.T + damping**2 * np.eye(6), twist)
    over = np.max(np.abs(dq) / limits.dq_max)
    return dq / over if over > 1.0 else dq
