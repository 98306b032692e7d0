"""The recorder's numpy kinematics against PyBullet's, on the URDF the simulator runs."""

from __future__ import annotations

import numpy as np
import pybullet as pb
import pybullet_data
import pytest

from civil.record.kinematics import (
    flange_from_hand,
    flange_pose,
    grasp_point,
    jacobian,
    resolved_rates,
)
from civil.runtime.limits import FRANKA

GRASP_LINK = 11  # panda_grasptarget in pybullet_data's panda.urdf
FINGERS = (9, 10)


@pytest.fixture(scope="module")
def panda():
    client = pb.connect(pb.DIRECT)
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    robot = pb.loadURDF("franka_panda/panda.urdf", useFixedBase=True, physicsClientId=client)
    yield client, robot
    pb.disconnect(client)


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    lo, hi = FRANKA.q_min + 0.1, FRANKA.q_max - 0.1
    return rng.uniform(lo, hi, size=(n, 7))


def test_grasp_point_and_jacobian_match_pybullet(panda) -> None:
    client, robot = panda
    for q in _poses(20):
        for j, qj in enumerate(q):
            pb.resetJointState(robot, j, qj, physicsClientId=client)
        for j in FINGERS:
            pb.resetJointState(robot, j, 0.04, physicsClientId=client)
        state = pb.getLinkState(
            robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=client
        )
        np.testing.assert_allclose(grasp_point(q), state[4], atol=1e-6)
        positions = [*q.tolist(), 0.04, 0.04]
        lin, ang = pb.calculateJacobian(
            robot, GRASP_LINK, [0, 0, 0], positions, [0.0] * 9, [0.0] * 9, physicsClientId=client
        )
        ours = jacobian(q)
        np.testing.assert_allclose(ours[:3], np.asarray(lin)[:, :7], atol=1e-6)
        np.testing.assert_allclose(ours[3:], np.asarray(ang)[:, :7], atol=1e-6)


HOME_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def test_resolved_rates_follow_the_twist_within_the_velocity_limits() -> None:
    rng = np.random.default_rng(1)
    for q in HOME_Q + rng.uniform(-0.3, 0.3, size=(20, 7)):  # where a teleoperator works
        twist = np.array([0.1, -0.05, 0.08, 0.0, 0.0, 0.3])
        dq = resolved_rates(q, twist)
        assert np.all(np.abs(dq) <= FRANKA.dq_max + 1e-9)
        got = jacobian(q) @ dq
        # Damped least squares: close to the twist away from singularities.
        assert np.linalg.norm(got - twist) < 0.05 * np.linalg.norm(twist)
    huge = resolved_rates(_poses(1)[0], np.array([50.0, 0, 0, 0, 0, 0]))
    assert np.max(np.abs(huge) / FRANKA.dq_max) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="6 finite"):
        resolved_rates(_poses(1)[0], np.array([np.nan, 0, 0, 0, 0, 0]))


def test_the_hand_hangs_from_the_flange_as_in_the_urdf(panda) -> None:
    """``flange_from_hand`` against PyBullet's panda_link8 (the flange: our flange_pose) and
    panda_hand, at a few poses: a hand camera calibrated on the flange is turned into the
    hand frame the model's metadata uses with it."""
    client, robot = panda
    link8, hand = 7, 8  # panda_link8, panda_hand in pybullet_data's panda.urdf

    def pose(link: int) -> np.ndarray:
        s = pb.getLinkState(robot, link, computeForwardKinematics=True, physicsClientId=client)
        out = np.eye(4)
        out[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        out[:3, 3] = s[4]
        return out

    for q in _poses(3):
        for j, qj in enumerate(q):
            pb.resetJointState(robot, j, qj, physicsClientId=client)
        np.testing.assert_allclose(pose(link8), flange_pose(q), atol=1e-6)
        np.testing.assert_allclose(
            np.linalg.inv(pose(link8)) @ pose(hand), flange_from_hand(), atol=1e-6
        )
