"""The reset's time bound: the time of a joint-space move from its distance at the scaled
limits, checked against Ruckig (the trajectory generator franky's JointMotion runs)."""

from __future__ import annotations

import numpy as np
import pytest
from ruckig import InputParameter, Result, Ruckig, Trajectory

from civil.franka.driver import (
    HOME_Q,
    RESET_MARGIN_S,
    RESET_SLACK,
    move_time_s,
    reset_time_bound_s,
)

# franky's planning limits against franky-sim (an FR3): the smaller of the FR3's and
# franky's defaults (the Panda's), as FrankaDriver sets them.
V = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
A = np.array([10.0, 7.5, 10.0, 10.0, 10.0, 10.0, 10.0])
J = np.array([5000.0, 3750.0, 5000.0, 5000.0, 5000.0, 5000.0, 5000.0])
SIM_START = np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])  # franky-sim's initial q


def ruckig_time(q0: np.ndarray, q1: np.ndarray, factor: float) -> float:
    inp = InputParameter(7)
    inp.current_position = q0.tolist()
    inp.target_position = q1.tolist()
    inp.max_velocity = (factor * V).tolist()
    inp.max_acceleration = (factor * A).tolist()
    inp.max_jerk = (factor * J).tolist()
    traj = Trajectory(7)
    assert Ruckig(7).calculate(inp, traj) == Result.Working
    return traj.duration


def test_one_long_joint_move_is_distance_over_speed_plus_the_ramps() -> None:
    q1 = HOME_Q.copy()
    q1[0] += 1.5
    t = move_time_s(HOME_Q, q1, V, A, J, 0.15)
    v, a, j = 0.15 * V[0], 0.15 * A[0], 0.15 * J[0]
    assert t == pytest.approx(1.5 / v + v / a + a / j)
    assert t == pytest.approx(ruckig_time(HOME_Q, q1, 0.15), rel=2e-3)


def test_the_slowest_joint_sets_the_time_and_no_distance_costs_nothing() -> None:
    # franky-sim's start to home: joints 2 and 4 move about 0.785 rad; joint 2 has the
    # lower acceleration limit, so it is the slower. Measured on franky-sim: 2.715 s.
    t = move_time_s(SIM_START, HOME_Q, V, A, J, 0.15)
    assert t == pytest.approx(ruckig_time(SIM_START, HOME_Q, 0.15), rel=5e-3)
    assert 2.6 < t < 2.8
    assert move_time_s(HOME_Q, HOME_Q, V, A, J, 0.15) == 0.0
    assert reset_time_bound_s(0.0) == RESET_MARGIN_S


def test_the_time_follows_the_factor_and_the_bound_adds_slack_and_margin() -> None:
    q1 = HOME_Q + 1.0 * np.array([1, 0, 0, 0, 0, 0, 0])
    slow = move_time_s(HOME_Q, q1, V, A, J, 0.1)
    fast = move_time_s(HOME_Q, q1, V, A, J, 0.2)
    # Only the cruise d/v scales with 1/factor: the ramps v/a and a/j scale v, a, j alike.
    assert slow - fast == pytest.approx(1.0 / (0.1 * V[0]) - 1.0 / (0.2 * V[0]))
    assert slow - 1.0 / (0.1 * V[0]) == pytest.approx(V[0] / A[0] + A[0] / J[0])
    assert reset_time_bound_s(slow) == pytest.approx(RESET_SLACK * slow + RESET_MARGIN_S)


@pytest.mark.parametrize("factor", [0.05, 0.15, 0.5, 1.0])
def test_it_is_never_shorter_than_ruckig_plans(factor: float) -> None:
    rng = np.random.default_rng(7)
    for scale in (0.001, 0.02, 0.2, 2.0):  # below and above the distances that reach v
        for _ in range(20):
            q1 = HOME_Q + rng.uniform(-scale, scale, 7)
            exact = ruckig_time(HOME_Q, q1, factor)
            assert move_time_s(HOME_Q, q1, V, A, J, factor) >= exact - 1e-9


def test_a_factor_outside_0_1_is_refused() -> None:
    for factor in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="dynamics factor"):
            move_time_s(HOME_Q, HOME_Q, V, A, J, factor)
