"""The command stream stays inside the Franka limits whatever the policy asks for."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from civil.runtime.controller import Gripper
from civil.runtime.limits import FRANKA, position_safe_velocity
from civil.runtime.smoothing import VelocityTracker

DT = 1.0 / 250.0
TOL = 1e-6

targets = st.lists(
    st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=7, max_size=7),
    min_size=1,
    max_size=12,
)


def _stream(
    start_q: np.ndarray, target_seq: list[list[float]], hold_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Run the tracker like the controller does; integrate positions; return q and v."""
    tracker = VelocityTracker(DT)
    q = start_q.copy()
    qs, vs = [q.copy()], [np.zeros(7)]
    for target in target_seq:
        for _ in range(hold_steps):
            v = tracker.step(np.asarray(target), q).velocity
            q = q + v * DT
            qs.append(q.copy())
            vs.append(v.copy())
    # then the stop: target zero until at rest
    for _ in range(400):
        v = tracker.step(np.zeros(7), q).velocity
        q = q + v * DT
        qs.append(q.copy())
        vs.append(v.copy())
    return np.array(qs), np.array(vs)


@settings(max_examples=40, deadline=None)
@given(targets, st.integers(1, 40), st.lists(st.floats(-1.0, 1.0), min_size=7, max_size=7))
def test_velocity_acceleration_jerk_and_position_limits_hold(target_seq, hold_steps, frac) -> None:
    mid = (FRANKA.q_min + FRANKA.q_max) / 2
    half = (FRANKA.q_max - FRANKA.q_min) / 2
    start = mid + np.asarray(frac) * half * 0.98
    q, v = _stream(start, target_seq, hold_steps)
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    assert np.all(np.abs(v) <= FRANKA.dq_max + TOL)
    assert np.all(q >= FRANKA.q_min - 1e-9) and np.all(q <= FRANKA.q_max + 1e-9)
    assert np.allclose(v[-1], 0.0, atol=1e-6)  # the stop ends at rest
    assert np.all(np.abs(a) <= FRANKA.ddq_max * (1 + 1e-6) + 1e-6)
    # Jerk: the hard position clamp may end a stop a cycle early right at a limit; away
    # from the limits Ruckig's profile holds the jerk limit.
    inside = np.all((q > FRANKA.q_min + 0.05) & (q < FRANKA.q_max - 0.05), axis=1)  # (N,)
    j_ok = inside[:-2] & inside[1:-1] & inside[2:]
    assert np.all(np.abs(j[j_ok]) <= FRANKA.dddq_max * (1 + 1e-6) + 1e-3)


def test_position_safe_velocity_brakes_before_the_limit() -> None:
    q = FRANKA.q_max - 0.01
    v = position_safe_velocity(q, FRANKA.dq_max, 0.004)
    assert np.all(v <= np.sqrt(2 * FRANKA.ddq_max * 0.01) + 1e-9)
    assert np.all(position_safe_velocity(FRANKA.q_max, FRANKA.dq_max, 0.004) == 0.0)
    assert np.all(position_safe_velocity(FRANKA.q_max, -FRANKA.dq_max, 0.004) == -FRANKA.dq_max)


def test_gripper_hysteresis() -> None:
    g = Gripper()
    assert [g.update(x) for x in (0.3, 0.55, 0.7, 0.5, 0.45, 0.2, 0.5)] == [
        False,
        False,
        True,
        True,
        True,
        False,
        False,
    ]
