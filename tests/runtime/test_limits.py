"""Combining the model's limits with the ones a driver advertises (ROBOT_INFO)."""

from __future__ import annotations

import numpy as np
import pytest

from civil.runtime import limits as L
from civil.runtime.protocol import Keys, RobotInfo
from civil.runtime.transport import ZenohSettings, free_endpoint, open_client_session


def test_the_stricter_of_panda_and_fr3_is_inside_both() -> None:
    both = L.limits_for_robot(L.FRANKA, L.robot_info_from_limits("fr3", L.FR3))
    for a in (L.FRANKA, L.FR3):
        assert np.all(both.q_min >= a.q_min) and np.all(both.q_max <= a.q_max)
        for name in ("dq_max", "ddq_max", "dddq_max"):
            assert np.all(getattr(both, name) <= getattr(a, name))
    # Each bound comes from whichever side is stricter: joint 6's lower limit is the FR3's,
    # joint 2's velocity the Panda's.
    assert both.q_min[5] == L.FR3.q_min[5] and both.dq_max[1] == L.FRANKA.dq_max[1]
    assert both.ddq_max[1] == 7.5 and both.ddq_max[0] == 10.0


def test_a_driver_without_info_leaves_the_model_limits() -> None:
    assert L.limits_for_robot(L.FRANKA, None) is L.FRANKA


def test_joint_count_mismatch_and_disjoint_ranges_are_refused() -> None:
    six = RobotInfo("ur5", -np.ones(6), np.ones(6), np.ones(6), np.ones(6), np.ones(6))
    with pytest.raises(L.LimitsError, match="6 joints"):
        L.limits_for_robot(L.FRANKA, six)
    q_min = L.FRANKA.q_min.copy()
    q_max = L.FRANKA.q_max.copy()
    q_min[3], q_max[3] = 0.5, 1.0  # joint 4 of a Panda lives below -0.0698
    odd = RobotInfo("odd", q_min, q_max, L.FRANKA.dq_max, L.FRANKA.ddq_max, L.FRANKA.dddq_max)
    with pytest.raises(L.LimitsError, match=r"joints \[4\]"):
        L.limits_for_robot(L.FRANKA, odd)


def test_scale_velocity_scales_only_velocities() -> None:
    slow = L.scale_velocity(L.FR3, 0.25)
    assert np.allclose(slow.dq_max, 0.25 * L.FR3.dq_max)
    assert np.array_equal(slow.ddq_max, L.FR3.ddq_max)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="fraction"):
            L.scale_velocity(L.FR3, bad)


def test_query_robot_info_over_zenoh() -> None:
    """A real queryable on loopback answers; a robot with none answers None in time."""
    from civil.runtime.transport import open_listening_session

    settings = ZenohSettings(endpoint=free_endpoint())
    driver = open_listening_session(settings)
    keys = Keys("limits_test")
    payload = L.robot_info_from_limits("fr3", L.FR3).encode()
    q = driver.declare_queryable(keys.info, lambda query: query.reply(query.key_expr, payload))
    client = open_client_session(settings)
    try:
        info = L.query_robot_info(client, keys)
        assert info is not None and info.model == "fr3"
        assert np.array_equal(L.info_limits(info).q_max, L.FR3.q_max)
        assert L.query_robot_info(client, Keys("nobody"), timeout_s=0.3) is None
    finally:
        q.undeclare()
        client.close()
        driver.close()
