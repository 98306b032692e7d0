"""The arm controller: a jerk-limited joint-velocity stream at the command rate.

It runs on its own thread, separate from the policy: the policy sets a target a few times
a second; the controller follows it with Ruckig at the command rate (default 250 Hz)
under the Franka velocity, acceleration and jerk limits, slows joints that approach a
position limit, and publishes every command with a time-to-live. ``stop`` brings the
target to zero and waits until the stream is at rest, under the same limits.

While the robot resets, the controller is silent (:meth:`silent`): every command carries
the gripper's state, and the reset decides it (a scenario can start with an object held).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import zenoh

from civil.common.realtime import request_realtime
from civil.runtime.limits import FRANKA, N_JOINTS, JointLimits
from civil.runtime.protocol import MAX_TTL_S, JointState, JointVelocityCommand, Keys
from civil.runtime.smoothing import VelocityTracker
from civil.runtime.transport import Latest

log = logging.getLogger(__name__)

GRIPPER_CLOSE_ABOVE = 0.6  # hysteresis on the policy's gripper output
GRIPPER_OPEN_BELOW = 0.4


@dataclass(frozen=True)
class ControllerConfig:
    rate_hz: float = 250.0
    ttl_s: float = 0.1  # a command is valid this long: 25 command periods (docs/protocol.md)
    limits: JointLimits = field(default_factory=lambda: FRANKA)
    rest_velocity: float = 1e-4  # rad/s: at rest below this on every joint

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"ControllerConfig.rate_hz must be positive, got {self.rate_hz}")
        if not 1.0 / self.rate_hz < self.ttl_s <= MAX_TTL_S:
            raise ValueError(
                f"ControllerConfig.ttl_s must exceed one command period and be at most "
                f"{MAX_TTL_S} s (the protocol's maximum), got {self.ttl_s}"
            )


class Gripper:
    """Open/closed from a continuous command, with hysteresis."""

    def __init__(self, closed: bool = False) -> None:
        self.closed = closed

    def update(self, command: float) -> bool:
        if command > GRIPPER_CLOSE_ABOVE:
            self.closed = True
        elif command < GRIPPER_OPEN_BELOW:
            self.closed = False
        return self.closed


@dataclass
class ControllerStats:
    commands: int = 0
    late_cycles: int = 0
    max_cycle_late_s: float = 0.0
    # Gaps between two commands longer than the ttl, when the driver's watchdog may
    # already have stopped the arm; silent() stretches (resets) do not count.
    command_gaps: int = 0
    max_command_gap_s: float = 0.0
    put_errors: int = 0  # commands Zenoh refused to send
    # Whether the controller thread runs under SCHED_FIFO (civil.common.realtime); None
    # before it started.
    realtime: bool | None = None


@dataclass(frozen=True)
class Fault:
    """Why the controller thread itself stopped following the policy (the loop turns it
    into a safety stop): ``reason`` is the summary's ``stopped_by``."""

    reason: str
    detail: str


class ArmController:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        states: Latest[JointState],
        config: ControllerConfig | None = None,
        record: bool = False,
    ) -> None:
        self.config = config or ControllerConfig()
        # Commands go out at once (express), ahead of anything else on the link, and are
        # never dropped by congestion control: a full queue waits (docs/protocol.md).
        self._pub = session.declare_publisher(
            keys.command,
            express=True,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._states = states
        self._tracker = VelocityTracker(1.0 / self.config.rate_hz, self.config.limits)
        self._lock = threading.Lock()
        self._put_lock = threading.Lock()  # held while a command is sent
        self._target = np.zeros(N_JOINTS)
        self._gripper = Gripper()
        self._seq = 0
        self._running = threading.Event()
        self._silent = False  # under the lock: publish nothing
        self._at_rest = threading.Event()
        self._at_rest.set()
        self._thread: threading.Thread | None = None
        self.stats = ControllerStats()
        # The episode the policy drives: (action timeout s, monotonic end time), or None.
        self._episode: tuple[float, float] | None = None
        self._target_at = 0.0  # monotonic time of the last set_target
        self._last_put: float | None = None  # monotonic time of the last command sent
        self.fault: Fault | None = None
        self.record = record
        self.log: list[tuple[float, np.ndarray]] = []  # (time, commanded velocity), when recording

    # ------------------------------------------------------------ policy side

    def set_target(self, dq: np.ndarray, gripper: float) -> None:
        dq = np.asarray(dq, dtype=float)
        if dq.shape != (N_JOINTS,) or not np.all(np.isfinite(dq)):
            raise ValueError(f"joint-velocity target must be {N_JOINTS} finite numbers, got {dq}")
        with self._lock:
            if self.fault is not None or (
                self._episode is not None and time.monotonic() >= self._episode[1]
            ):
                return  # stopping: the loop raises the fault, or the episode is over
            self._target = np.clip(dq, -self.config.limits.dq_max, self.config.limits.dq_max)
            self._target_at = time.monotonic()
            self._gripper.update(float(gripper))
            self._at_rest.clear()

    def begin_episode(self, action_timeout_s: float, ends_at: float) -> None:
        """From now on the controller thread itself ramps the arm to rest when no
        :meth:`set_target` came for ``action_timeout_s`` (a :class:`Fault`,
        ``stale_action``) and once ``ends_at`` (monotonic s) has passed, whatever the
        policy loop is doing; a command gap longer than the ttl is a fault too."""
        with self._lock:
            self._episode = (action_timeout_s, ends_at)
            self._target_at = time.monotonic()
            self.fault = None

    def end_episode(self) -> None:
        with self._lock:
            self._episode = None
            self._target = np.zeros(N_JOINTS)

    @property
    def target(self) -> np.ndarray:
        with self._lock:
            return self._target.copy()

    @property
    def velocity(self) -> np.ndarray:
        return self._tracker.velocity.copy()

    @property
    def gripper_closed(self) -> bool:
        return self._gripper.closed

    def reset(self, gripper_closed: bool = False) -> None:
        """Forget the target (at the start of an episode, after the driver reset)."""
        with self._lock:
            self._target = np.zeros(N_JOINTS)
            self._gripper.closed = gripper_closed
            self._tracker.reset(np.zeros(N_JOINTS))
            self._at_rest.set()

    @contextmanager
    def silent(self) -> Iterator[None]:
        """Publish nothing inside the block: for a reset of the robot, which sets the
        arm and the gripper itself. Once entered, no command of this controller is sent
        until the block ends; the driver's watchdog holds the arm meanwhile, so enter it
        with the arm at rest (:meth:`stop_motion`). Call :meth:`reset` inside it with the
        gripper state the reset left, so that the first command after it agrees."""
        with self._lock:
            self._silent = True
        with self._put_lock:  # a command being sent is out before the block begins
            pass
        try:
            yield
        finally:
            with self._lock:
                self._silent = False
                self._last_put = None  # a silence asked for is no gap

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="civil-controller", daemon=True)
        self._thread.start()

    def stop_motion(self, timeout: float = 2.0) -> bool:
        """Ramp to zero velocity under the jerk limits; True once at rest."""
        with self._lock:
            self._target = np.zeros(N_JOINTS)
            if np.all(np.abs(self._tracker.velocity) < self.config.rest_velocity):
                self._at_rest.set()
        return self._at_rest.wait(timeout)

    def close(self) -> None:
        """Stop the arm, then stop publishing (the driver's watchdog holds it at rest)."""
        if self._thread is not None and self._thread.is_alive():
            self.stop_motion()
            self._running.clear()
            self._thread.join(timeout=1.0)
        self._pub.undeclare()

    # ------------------------------------------------------------ controller thread

    def _run(self) -> None:
        self.stats.realtime = request_realtime()
        if not self.stats.realtime:
            log.warning(
                "the controller thread runs at normal priority (SCHED_FIFO refused): on a "
                "loaded machine a command gap can stop the arm (docs/real-robot.md)"
            )
        period = 1.0 / self.config.rate_hz
        nxt = time.perf_counter()
        while self._running.is_set():
            state, _ = self._states.get()
            with self._lock:
                target = self._target.copy()
                closed = self._gripper.closed
                # With no joint state yet there is nothing to limit against: command rest.
                v = (
                    np.zeros(N_JOINTS)
                    if state is None
                    else self._tracker.step(target, state.q).velocity
                )
                if state is not None and self._tracker.outside.any():
                    self._past_limit(state.q)
                if not np.any(target) and np.all(np.abs(v) < self.config.rest_velocity):
                    self._at_rest.set()
            # Sent outside the policy's lock: a send that waits (congestion control
            # "block", docs/protocol.md) must not hold up set_target. silent() waits for a
            # send in flight, and none starts once it has begun.
            with self._put_lock:
                if not self._silent:
                    self._publish(v, closed)
            with self._lock:
                # After the gap check: a stall shows as the gap it made, not as an old action.
                self._guard(time.monotonic())
            nxt += period
            delay = nxt - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                self.stats.late_cycles += 1
                self.stats.max_cycle_late_s = max(self.stats.max_cycle_late_s, -delay)
                if delay < -0.1:
                    nxt = time.perf_counter()

    def _publish(self, v: np.ndarray, closed: bool) -> None:
        self._seq += 1
        cmd = JointVelocityCommand(
            seq=self._seq,
            time=time.time(),
            ttl=self.config.ttl_s,
            dq=v,
            gripper=1.0 if closed else 0.0,
        )
        try:
            self._pub.put(cmd.encode())
        except zenoh.ZError:
            self.stats.put_errors += 1
        self.stats.commands += 1
        with self._lock:
            self._note_gap(time.monotonic())
        if self.record:
            self.log.append((time.perf_counter(), v.copy()))

    def _guard(self, now: float) -> None:
        """Under the lock, each cycle: zero the target when the episode's time is up or
        the policy's last action is too old."""
        if self._episode is None:
            return
        timeout, ends_at = self._episode
        if now >= ends_at:
            self._target = np.zeros(N_JOINTS)
        elif self.fault is None and now - self._target_at > timeout:
            self._target = np.zeros(N_JOINTS)
            self.fault = Fault(
                "stale_action",
                f"no policy action for {(now - self._target_at) * 1e3:.0f} ms "
                f"(limit {timeout * 1e3:.0f} ms)",
            )

    def _note_gap(self, now: float) -> None:
        """Under the lock, after each command sent: a gap longer than the ttl is counted,
        and during an episode it is a fault."""
        if self._last_put is not None:
            gap = now - self._last_put
            self.stats.max_command_gap_s = max(self.stats.max_command_gap_s, gap)
            if gap > self.config.ttl_s:
                self.stats.command_gaps += 1
                if self._episode is not None and self.fault is None:
                    self._target = np.zeros(N_JOINTS)
                    self.fault = Fault(
                        "command_gap",
                        f"{gap * 1e3:.0f} ms between two commands, longer than their "
                        f"{self.config.ttl_s * 1e3:.0f} ms ttl",
                    )
        self._last_put = now

    def _past_limit(self, q: np.ndarray) -> None:
        """Under the lock: a joint is past its position limit. The tracker brakes it under
        the limits; the target goes to zero and, during an episode, it is a fault."""
        self._target = np.zeros(N_JOINTS)
        if self._episode is None or self.fault is not None:
            return
        lim = self.config.limits
        j = int(np.flatnonzero(self._tracker.outside)[0])
        side, bound = ("upper", lim.q_max[j]) if q[j] > lim.q_max[j] else ("lower", lim.q_min[j])
        self.fault = Fault(
            "joint_limit", f"joint {j + 1} at {q[j]:.4f} rad is past its {side} limit {bound} rad"
        )
