"""Franka Emika Panda joint limits, from Franka's published control parameters.

These are the limits the whole system obeys. PyBullet's URDF carries different (wider)
ones; never use those.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

N_JOINTS = 7


def _array(values: list[float]) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of a 7-DoF arm. Positions in rad, derivatives in rad/s^k."""

    q_min: np.ndarray = field(
        default_factory=lambda: _array(
            [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
        )
    )
    q_max: np.ndarray = field(
        default_factory=lambda: _array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
    )
    dq_max: np.ndarray = field(
        default_factory=lambda: _array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
    )
    ddq_max: np.ndarray = field(
        default_factory=lambda: _array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    )
    dddq_max: np.ndarray = field(
        default_factory=lambda: _array([7500, 3750, 5000, 6250, 7500, 10000, 10000])
    )

    def __post_init__(self) -> None:
        for name in ("q_min", "q_max", "dq_max", "ddq_max", "dddq_max"):
            value = getattr(self, name)
            if value.shape != (N_JOINTS,):
                raise ValueError(
                    f"JointLimits.{name} must have shape ({N_JOINTS},), got {value.shape}"
                )
        if not np.all(self.q_min < self.q_max):
            raise ValueError(
                f"JointLimits.q_min must be below q_max, got {self.q_min} / {self.q_max}"
            )
        for name in ("dq_max", "ddq_max", "dddq_max"):
            if not np.all(getattr(self, name) > 0):
                raise ValueError(f"JointLimits.{name} must be positive, got {getattr(self, name)}")

    def to_json(self) -> dict[str, list[float]]:
        return {
            name: getattr(self, name).tolist()
            for name in ("q_min", "q_max", "dq_max", "ddq_max", "dddq_max")
        }


FRANKA = JointLimits()


def position_safe_velocity(
    q: np.ndarray,
    dq: np.ndarray,
    dt: float,
    limits: JointLimits = FRANKA,
    margin: float = 0.0,
    decel_fraction: float = 1.0,
) -> np.ndarray:
    """Clamp joint velocities (rad/s) so that a joint at position q (rad) can still stop
    before its position limit under the acceleration limit, and does not cross it in the
    next step of dt seconds.

    ``margin`` (rad) keeps the stop point that far inside the limit; ``decel_fraction``
    plans the braking with that fraction of the acceleration limit, leaving a jerk-limited
    follower room to track the braking curve.
    """
    lo = limits.q_min + margin
    hi = limits.q_max - margin
    v = np.clip(dq, -limits.dq_max, limits.dq_max)
    # Largest speed from which the joint stops within the remaining distance: v^2 = 2 a d.
    room_up = np.maximum(hi - q, 0.0)
    room_down = np.maximum(q - lo, 0.0)
    a = decel_fraction * limits.ddq_max
    v_up = np.minimum(np.sqrt(2.0 * a * room_up), room_up / dt)
    v_down = np.minimum(np.sqrt(2.0 * a * room_down), room_down / dt)
    return np.clip(v, -v_down, v_up)
