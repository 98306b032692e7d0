"""Franka joint limits, from Franka's published control parameters, and how a driver's
limits combine with them.

:data:`FRANKA` (the Panda's) are the limits the whole system obeys by default. PyBullet's
URDF carries different (wider) ones; never use those. :data:`FR3` are the Franka Research
3's. A driver advertises the limits it enforces (``ROBOT_INFO``, docs/protocol.md); a
client plans within the stricter of its own and the driver's (:func:`limits_for_robot`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from civil.runtime.protocol import Keys, ProtocolError, RobotInfo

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

# Franka Research 3 (Franka's "Limits for Franka Research 3"). Its velocity limits also
# shrink near the position limits (libfranka's computeUpperLimitsJointVelocity); a driver
# keeps a margin from the position limits for that.
FR3 = JointLimits(
    q_min=_array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    q_max=_array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    dq_max=_array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    ddq_max=_array([10.0] * N_JOINTS),
    dddq_max=_array([5000.0] * N_JOINTS),
)

MODELS: dict[str, JointLimits] = {"panda": FRANKA, "fr3": FR3}


class LimitsError(ValueError):
    """A driver's limits that cannot be combined with the model's (joint count, no overlap)."""


def stricter(a: JointLimits, b: JointLimits) -> JointLimits:
    """Per joint, the narrower position range and the lower velocity, acceleration and
    jerk limits of ``a`` and ``b``. Raises :class:`LimitsError` where the ranges do not
    overlap."""
    q_min = np.maximum(a.q_min, b.q_min)
    q_max = np.minimum(a.q_max, b.q_max)
    if not np.all(q_min < q_max):
        joints = [int(j) + 1 for j in np.flatnonzero(q_min >= q_max)]
        raise LimitsError(f"the position ranges of joints {joints} do not overlap")
    return JointLimits(
        q_min=_array(q_min.tolist()),
        q_max=_array(q_max.tolist()),
        dq_max=_array(np.minimum(a.dq_max, b.dq_max).tolist()),
        ddq_max=_array(np.minimum(a.ddq_max, b.ddq_max).tolist()),
        dddq_max=_array(np.minimum(a.dddq_max, b.dddq_max).tolist()),
    )


def scale_velocity(limits: JointLimits, fraction: float) -> JointLimits:
    """``limits`` with the velocity limits scaled by ``fraction`` (0 < fraction <= 1)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"velocity fraction must be in (0, 1], got {fraction}")
    return replace(limits, dq_max=_array((limits.dq_max * fraction).tolist()))


def info_limits(info: RobotInfo) -> JointLimits:
    """The limits a ``ROBOT_INFO`` advertises; :class:`LimitsError` unless it has 7 joints."""
    if info.n_joints != N_JOINTS:
        raise LimitsError(
            f"robot {info.model!r} has {info.n_joints} joints, this runtime drives {N_JOINTS}"
        )
    return JointLimits(**{name: _array(getattr(info, name).tolist()) for name in RobotInfo._FIELDS})


def limits_for_robot(model: JointLimits, info: RobotInfo | None) -> JointLimits:
    """The limits to plan with: the stricter of the model's and the driver's.

    ``info`` None (a driver that does not answer ``civil/<robot>/info``) leaves the model's.
    Raises :class:`LimitsError` when the driver's robot has another joint count, or a
    joint whose ranges do not overlap.
    """
    if info is None:
        return model
    return stricter(model, info_limits(info))


def robot_info_from_limits(model: str, limits: JointLimits) -> RobotInfo:
    """The ``ROBOT_INFO`` a driver that enforces ``limits`` answers with."""
    return RobotInfo(model, **limits.to_json())


def query_robot_info(session: Any, keys: Keys, timeout_s: float = 2.0) -> RobotInfo | None:
    """Ask the driver on ``session`` (a Zenoh session) for its ``ROBOT_INFO``.

    None when nothing answers within ``timeout_s`` (a driver that predates the message);
    :class:`LimitsError` for a reply that is not a valid ``ROBOT_INFO``.
    """
    for reply in session.get(keys.info, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            return RobotInfo.decode(reply.ok.payload.to_bytes())
        except ProtocolError as exc:
            raise LimitsError(f"malformed robot info from {keys.info}: {exc}") from None
    return None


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
