"""Jerk-limited joint-velocity streams with Ruckig, and the position limits Ruckig ignores.

Ruckig's community edition has no position limits in its velocity interface; every caller
therefore passes targets through :func:`civil.runtime.limits.position_safe_velocity` first,
which :class:`VelocityTracker` does for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import (
    ControlInterface,
    InputParameter,
    OutputParameter,
    Result,
    Ruckig,
    Synchronization,
)

from civil.runtime.limits import FRANKA, N_JOINTS, JointLimits, position_safe_velocity


@dataclass(frozen=True)
class TrackerStep:
    velocity: np.ndarray  # (7,) rad/s, what to command this cycle
    acceleration: np.ndarray  # (7,) rad/s^2
    at_target: bool  # the stream has reached the target velocity


class VelocityTracker:
    """Follows a joint-velocity target at a fixed cycle time under the velocity,
    acceleration and jerk limits; each :meth:`step` advances one cycle of ``dt`` s.

    ``margin_rad`` keeps stops that far inside the position limits.
    """

    def __init__(self, dt: float, limits: JointLimits = FRANKA, margin_rad: float = 0.01) -> None:
        if dt <= 0:
            raise ValueError(f"VelocityTracker dt must be positive, got {dt}")
        self.dt = dt
        self.limits = limits
        self.margin_rad = margin_rad
        self._otg = Ruckig(N_JOINTS, dt)
        self._inp = InputParameter(N_JOINTS)
        self._out = OutputParameter(N_JOINTS)
        self._inp.control_interface = ControlInterface.Velocity
        # Each joint on its own: time-synchronising them would make one joint's braking
        # wait for another's, and overshoot the braking curve near a position limit.
        self._inp.synchronization = Synchronization.No
        self._inp.max_velocity = limits.dq_max.tolist()
        self._inp.max_acceleration = limits.ddq_max.tolist()
        self._inp.max_jerk = limits.dddq_max.tolist()
        self._inp.target_acceleration = [0.0] * N_JOINTS
        self.reset(np.zeros(N_JOINTS))

    def reset(self, velocity: np.ndarray, acceleration: np.ndarray | None = None) -> None:
        """Start from this velocity (rad/s) and acceleration (rad/s^2, default zero)."""
        v = np.clip(np.asarray(velocity, dtype=float), -self.limits.dq_max, self.limits.dq_max)
        a = np.zeros(N_JOINTS) if acceleration is None else np.asarray(acceleration, dtype=float)
        a = np.clip(a, -self.limits.ddq_max, self.limits.ddq_max)
        self._inp.current_position = [0.0] * N_JOINTS
        self._inp.current_velocity = v.tolist()
        self._inp.current_acceleration = a.tolist()
        self._inp.target_velocity = v.tolist()
        self.velocity = v
        self.acceleration = a
        self.outside = np.zeros(N_JOINTS, dtype=bool)  # joints past a position limit

    def step(self, target: np.ndarray, q: np.ndarray) -> TrackerStep:
        """One cycle toward ``target`` (rad/s) for an arm at ``q`` (rad)."""
        # Brake toward the limits at half the acceleration limit, so that the jerk-limited
        # profile can follow the braking curve and the hard clip below never has to act.
        safe_target = position_safe_velocity(
            q, target, self.dt, self.limits, self.margin_rad, decel_fraction=0.5
        )
        self._inp.target_velocity = safe_target.tolist()
        result = self._otg.update(self._inp, self._out)
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"Ruckig failed with {result}")
        self._out.pass_to_input(self._inp)
        v = np.asarray(self._out.new_velocity)
        # Never cross a limit, whatever the profile would do. A joint already past one
        # (pushed there, or reported there) cannot be kept inside: clipping it would stop
        # it in one cycle, far beyond the acceleration limit; the target above brakes it
        # under the limits instead, and the caller stops (see ``outside``).
        self.outside = (q > self.limits.q_max) | (q < self.limits.q_min)
        clipped = position_safe_velocity(q, v, self.dt, self.limits, 0.0)
        clipped[self.outside] = v[self.outside]
        if not np.array_equal(clipped, v):
            self._inp.current_velocity = clipped.tolist()
            v = clipped
        self.velocity = v
        self.acceleration = np.asarray(self._out.new_acceleration)
        return TrackerStep(
            velocity=v,
            acceleration=self.acceleration,
            at_target=bool(np.allclose(v, safe_target, atol=1e-6)),
        )
