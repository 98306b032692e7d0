"""The libfranka driver: a Franka (FR3 or Panda) behind the wire protocol, through franky.

Threads, and who owns what:
- the control loop (the caller of :meth:`FrankaDriver.run`) owns the ``franky.Robot``: at
  ``control_hz`` it reads the robot state, publishes it, takes the newest command, runs the
  watchdog, sends the velocity target to franky and serves resets;
- franky's own control thread (libfranka's 1 kHz loop) follows each target under the
  acceleration and jerk limits with its Ruckig generator. Every target is sent as a motion
  that holds it only until the command's time-to-live runs out and then ramps to zero by
  itself, so a driver process that stalls cannot keep the arm moving;
- a gripper thread owns the ``franky.Gripper``: it reads the finger width and opens or
  closes the fingers when the commanded state changes, without blocking the control loop;
- Zenoh's threads decode commands and reset queries and hand them to the control loop.

Any franky or libfranka exception (a reflex, a lost connection) puts the driver in
``FAULT`` with the error text; it then follows no command until a reset request asks for
recovery explicitly (``{"recover": true}``).

A reset is a joint-space move (``franky.JointMotion``) at ``reset_dynamics`` of the
velocity, acceleration and jerk limits franky plans with. Its time is bounded by the
distance to travel (:func:`reset_time_bound_s`: the move's time at those scaled limits,
times ``RESET_SLACK``, plus ``RESET_MARGIN_S``), counted on the robot's own clock
(``RobotState.time``, 1 kHz): a real arm keeps the wall clock, a simulator on a loaded
machine runs slower than it and the bound follows. A robot clock that stands still for
``CLOCK_STALL_S`` of wall time fails the reset too.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import franky
import numpy as np

from civil.runtime.endpoint import DriverEndpoint, Pacer, stats_summary
from civil.runtime.limits import (
    MODELS,
    N_JOINTS,
    JointLimits,
    robot_info_from_limits,
    scale_velocity,
    stricter,
)
from civil.runtime.protocol import (
    DriverMode,
    Keys,
    ProtocolError,
    ResetReply,
    ResetRequest,
    parse_document,
)
from civil.runtime.transport import ZenohSettings

log = logging.getLogger(__name__)

HOME_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # rad, civil-sim's home
REST_VELOCITY = 1e-3  # rad/s: below this on every joint's desired velocity the arm is at rest
REACHED_RAD = 0.01  # a reset reached its configuration within this on every joint
TRACKING_RAD = 0.05  # ... and failed beyond this once SETTLE_S passed
SETTLE_S = 0.5  # how long a reset waits for the joints to settle on its target
GRIPPER_TRAVEL_M = 0.08  # the Franka Hand's full opening: a reset opens at most this far
RESET_SLACK = 1.5  # a reset's bound: this multiple of the move's time at its limits ...
# ... plus this (robot time, s). franky-sim on a loaded CI machine once took longer than
# 1.1x + 1 s for a 2.7 s move.
RESET_MARGIN_S = 2.0
CLOCK_STALL_S = 2.0  # wall time the robot's clock may stand still during a reset
STOP_TIMEOUT_S = 2.0  # how long a ramp to rest may take before it counts as failed


class FrankaError(RuntimeError):
    """The robot cannot be driven (refused at start-up: connection, unknown model)."""


@dataclass(frozen=True)
class FrankaConfig:
    fci_ip: str
    robot: str = "franka"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    control_hz: float = 200.0  # target updates and joint states
    status_hz: float = 10.0
    max_speed: float = 0.25  # fraction of the velocity limits commands are clamped to
    reset_dynamics: float = 0.15  # franky's relative dynamics factor of reset motions
    realtime: bool = True  # False: run without real-time scheduling (--realtime ignore)
    gripper: bool = True
    gripper_speed: float = 0.05  # m/s
    gripper_force: float = 20.0  # N, grasping force when closing
    margin_rad: float = 0.05  # commands stop this far inside the position limits
    home_q: tuple[float, ...] = tuple(HOME_Q)

    def __post_init__(self) -> None:
        Keys(self.robot)  # validates the name
        for name in ("control_hz", "status_hz", "gripper_speed", "gripper_force"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"FrankaConfig.{name} must be a positive number, got {value!r}")
        if self.control_hz < 100:
            raise ValueError(f"FrankaConfig.control_hz must be >= 100, got {self.control_hz}")
        for name in ("max_speed", "reset_dynamics"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"FrankaConfig.{name} must be in (0, 1], got {value!r}")
        if not 0.0 <= self.margin_rad < 0.5:
            raise ValueError(f"FrankaConfig.margin_rad must be in [0, 0.5), got {self.margin_rad}")
        if len(self.home_q) != N_JOINTS:
            raise ValueError(f"FrankaConfig.home_q must have {N_JOINTS} values")


@dataclass
class DriverStats:
    ticks: int = 0
    wall_time_s: float = 0.0
    overruns: int = 0  # control ticks that started late by more than one period
    states_published: int = 0
    motions_sent: int = 0
    commands_received: int = 0
    commands_malformed: int = 0
    commands_missed: int = 0  # seq jumps between consecutive arrivals
    commands_superseded: int = 0  # arrived, never acted on: a newer one came first
    resets: int = 0
    faults: int = 0
    command_latency_s: list[float] = field(default_factory=list, repr=False)
    tick_lateness_s: list[float] = field(default_factory=list, repr=False)

    def summary(self) -> dict[str, float | int]:
        """Counters and tails of command latency and tick lateness
        (``civil.runtime.endpoint.stats_summary``)."""
        return stats_summary(self)


@dataclass
class ResetJob:
    """A reset for the control loop: where to go, whether to recover first."""

    q: np.ndarray
    recover: bool = False
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool = False
    message: str = ""
    episode: int = 0


def parse_reset(text: str, limits: JointLimits, home: np.ndarray, margin: float) -> ResetJob:
    """A reset document for a real arm: empty (home), ``{"q": [7 rad]}`` (that joint
    configuration), ``{"recover": true}`` (with or without ``q``: leave a fault first).

    A scene, a task scenario or a sample request is for simulators: the arm goes home.
    Raises :class:`ProtocolError` for anything malformed or a ``q`` outside the limits.
    """
    if not text:
        return ResetJob(home.copy())
    doc = parse_document(text, "reset document")
    if not isinstance(doc, dict):
        raise ProtocolError("a reset document must be a JSON object")
    recover = doc.get("recover", False)
    if not isinstance(recover, bool):
        raise ProtocolError(f"recover must be true or false, got {recover!r}")
    if "q" not in doc:
        return ResetJob(home.copy(), recover=recover)
    q = doc["q"]
    if (
        not isinstance(q, list)
        or len(q) != N_JOINTS
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in q)
    ):
        raise ProtocolError(f"q must be a list of {N_JOINTS} numbers (rad)")
    target = np.asarray(q, dtype=np.float64)
    outside = (target < limits.q_min + margin) | (target > limits.q_max - margin)
    if np.any(outside):
        joints = [int(j) + 1 for j in np.flatnonzero(outside)]
        raise ProtocolError(
            f"q of joints {joints} is outside the limits less a {margin} rad margin"
        )
    return ResetJob(target, recover=recover)


def urdf_limits(urdf: str) -> tuple[str, JointLimits | None]:
    """The robot's name and the position and velocity limits of its first seven revolute
    joints in its URDF (``franky.Robot.model_urdf``); None where they cannot be read."""
    root = ET.fromstring(urdf)
    name = root.get("name", "")
    lows, highs, vels = [], [], []
    for joint in root.iter("joint"):
        limit = joint.find("limit")
        if joint.get("type") != "revolute" or limit is None:
            continue
        lows.append(float(limit.get("lower", "nan")))
        highs.append(float(limit.get("upper", "nan")))
        vels.append(float(limit.get("velocity", "nan")))
    if len(lows) < N_JOINTS or not np.all(np.isfinite(lows + highs + vels)):
        return name, None
    wide = np.full(N_JOINTS, np.inf)
    try:
        return name, JointLimits(
            q_min=np.asarray(lows[:N_JOINTS]),
            q_max=np.asarray(highs[:N_JOINTS]),
            dq_max=np.asarray(vels[:N_JOINTS]),
            ddq_max=wide,
            dddq_max=wide,
        )
    except ValueError:
        return name, None


def robot_limits(urdf: str, model: str | None) -> tuple[str, JointLimits]:
    """The robot's model name and its limits: the published ones for the model (from the
    URDF's robot name unless ``model`` is given), narrowed to the URDF's where stricter."""
    name, from_urdf = urdf_limits(urdf)
    model = model or name
    if model not in MODELS:
        raise FrankaError(
            f"unknown robot model {model!r} (the robot's URDF names {name!r}); "
            f"known: {', '.join(sorted(MODELS))}"
        )
    limits = MODELS[model]
    return model, stricter(limits, from_urdf) if from_urdf is not None else limits


def move_time_s(
    q0: np.ndarray,
    q1: np.ndarray,
    dq_max: np.ndarray,
    ddq_max: np.ndarray,
    dddq_max: np.ndarray,
    factor: float,
) -> float:
    """An upper bound on the time (s) of a joint-space move from rest at ``q0`` to rest at
    ``q1`` (rad) under jerk-limited profiles, the limits (rad/s, rad/s², rad/s³) scaled by
    ``factor`` as franky's relative dynamics factor scales them.

    Per joint, with v, a, j the scaled limits and d the distance: d/v + v/a + a/j, the exact
    time of a profile that reaches both v and a. A shorter move takes less: below the
    distance that reaches v, the time-optimal profile's time falls faster than d/v does;
    where a is never reached, its time d/v + 2·sqrt(v/j) is at most this (AM-GM). The
    joints are synchronised to the slowest one, which from rest to rest takes no longer.
    """
    if not 0.0 < factor <= 1.0:
        raise ValueError(f"the dynamics factor must be in (0, 1], got {factor}")
    d = np.abs(np.asarray(q1, np.float64) - np.asarray(q0, np.float64))
    v, a, j = (factor * np.asarray(x, np.float64) for x in (dq_max, ddq_max, dddq_max))
    t = np.where(d > 0.0, d / v + v / a + a / j, 0.0)
    return float(t.max())


def reset_time_bound_s(move_s: float) -> float:
    """How long (robot time, s) a reset may take to do what takes ``move_s`` at its limits."""
    return RESET_SLACK * move_s + RESET_MARGIN_S


def _error_text(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return f"{type(exc).__name__}: {text}"


class GripperWorker:
    """Owns the gripper: opens or closes it when asked, never blocking the caller, and
    keeps the latest finger width (m)."""

    def __init__(self, gripper: franky.Gripper, speed: float, force: float) -> None:
        self._gripper = gripper
        self._speed = speed
        self._force = force
        self.width = float(gripper.width)
        self.error = ""
        self._want_closed: bool | None = None
        self.settled = threading.Event()  # the last open or close asked for has finished
        self.settled.set()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="civil-gripper", daemon=True)
        self._thread.start()

    def set_closed(self, closed: bool) -> None:
        if closed != self._want_closed:
            self.settled.clear()
            self._want_closed = closed
            self._wake.set()

    def _loop(self) -> None:
        issued: bool | None = None
        future: franky.BoolFuture | None = None
        while not self._stop.is_set():
            try:
                want = self._want_closed
                if want is not None and want != issued:
                    if future is not None and not future.wait(0.0):
                        self._gripper.stop()
                    if want:
                        # Close on whatever is between the fingers: any width counts as a grasp.
                        future = self._gripper.grasp_async(
                            0.0, self._speed, self._force, epsilon_inner=1.0, epsilon_outer=1.0
                        )
                    else:
                        future = self._gripper.open_async(self._speed)
                    issued = want
                if future is not None and want == issued and future.wait(0.0):
                    self.settled.set()
                self.width = float(self._gripper.width)
            except Exception as exc:  # the gripper is gone or refused: the arm must know
                self.error = f"gripper: {_error_text(exc)}"
                log.error(self.error)
                return
            self._wake.wait(0.05)
            self._wake.clear()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=1.0)


class FrankaDriver:
    """A Franka behind the wire protocol. Create (connects), :meth:`run` until ``stop``."""

    def __init__(self, config: FrankaConfig, model: str | None = None) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        self.stats = DriverStats()
        self._stop = threading.Event()
        self._resets: queue.SimpleQueue[ResetJob] = queue.SimpleQueue()
        self._dt = 1.0 / config.control_hz
        self._t0 = time.monotonic()
        realtime = (
            franky.RealtimeConfig.Enforce if config.realtime else franky.RealtimeConfig.Ignore
        )
        try:
            self._robot = franky.Robot(config.fci_ip, realtime_config=realtime)
            model_name, limits = robot_limits(self._robot.model_urdf, model)
            self._gripper = (
                GripperWorker(
                    franky.Gripper(config.fci_ip), config.gripper_speed, config.gripper_force
                )
                if config.gripper
                else None
            )
        except FrankaError:
            raise
        except Exception as exc:
            raise FrankaError(
                f"cannot drive the robot at {config.fci_ip}: {_error_text(exc)}"
            ) from None
        self.model = model_name
        self.limits = scale_velocity(limits, config.max_speed)
        # franky's motion generator follows targets under these (its own defaults are the
        # Panda's, wider than an FR3's on some joints). Velocity targets are clamped to
        # self.limits here; a reset's motion runs at reset_dynamics of the robot's own.
        planned = []
        for name, ours in (
            ("joint_velocity_limit", limits.dq_max),
            ("joint_acceleration_limit", self.limits.ddq_max),
            ("joint_jerk_limit", self.limits.dddq_max),
        ):
            limit = getattr(self._robot, name)
            limit.set(np.minimum(ours, limit.max))
            planned.append(np.asarray(limit.get(), dtype=np.float64))
        # What franky's JointMotion plans with (rad/s, rad/s², rad/s³), before a motion's
        # own relative dynamics factor; a reset's time bound follows from these.
        self._motion_limits = (planned[0], planned[1], planned[2])
        self._home = np.asarray(config.home_q, dtype=np.float64)
        self._mode = DriverMode.IDLE
        self._tripped = False
        self._last_error = ""
        self._episode = 0
        self._moving = False  # a velocity motion of ours may still be running
        self._q = np.asarray(self._robot.current_joint_positions, dtype=np.float64)
        self._dq = np.zeros(N_JOINTS)
        self._dq_d = np.zeros(N_JOINTS)
        self._q_d = self._q.copy()
        self._robot_time_s = self._robot.state.time.to_msec() / 1e3  # the robot's own clock
        self._serving = threading.Event()  # cleared once run() serves no more resets
        self._serving.set()

        self._endpoint = DriverEndpoint(
            config.zenoh,
            self.keys,
            robot_info_from_limits(self.model, self.limits),
            self.stats,
            self._on_reset,
            lambda: self._episode,
        )
        log.info(
            "driving %s at %s: velocity limits %s rad/s",
            self.model,
            config.fci_ip,
            np.round(self.limits.dq_max, 3).tolist(),
        )

    # ------------------------------------------------------------ public

    def stop(self) -> None:
        """Ask :meth:`run` to return; safe from signal handlers and other threads."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> DriverStats:
        """Follow commands until :meth:`stop` (or ``duration_s`` of wall time)."""
        start = time.perf_counter()
        pacer = Pacer(self._dt, self.stats)
        next_status = 0.0
        try:
            while not self._stop.is_set():
                now = time.perf_counter()
                if duration_s is not None and now - start >= duration_s:
                    break
                self._serve_resets()
                self._tick()
                self.stats.ticks += 1
                if now - start >= next_status:
                    self._publish_status()
                    next_status += 1.0 / self.config.status_hz
                pacer.wait()
        finally:
            self.stats.wall_time_s = time.perf_counter() - start
            self._stop.set()
            self._serving.clear()
        return self.stats

    def close(self) -> None:
        """Bring the arm to rest, then leave Zenoh and the robot."""
        self._stop.set()
        self._serving.clear()
        if self._mode is not DriverMode.FAULT:
            with contextlib.suppress(Exception):
                self._ramp_to_rest()
        if self._gripper is not None:
            self._gripper.close()
        self._endpoint.close()

    # ------------------------------------------------------------ control loop

    def _tick(self) -> None:
        try:
            self._read_state()
            self._publish_state()
            if self._mode is not DriverMode.FAULT:
                self._follow()
                if self._moving:
                    self._robot.poll_motion()  # raises what the control thread caught
        except Exception as exc:
            if self._mode is not DriverMode.FAULT:
                self._fault(exc)
        if self._gripper is not None and self._gripper.error and self._mode is not DriverMode.FAULT:
            self._fault(RuntimeError(self._gripper.error))

    def _read_state(self) -> None:
        state = self._robot.state
        self._q = np.asarray(state.q, dtype=np.float64)
        self._dq = np.asarray(state.dq, dtype=np.float64)
        self._dq_d = np.asarray(state.dq_d, dtype=np.float64)
        self._q_d = np.asarray(state.q_d, dtype=np.float64)
        self._robot_time_s = state.time.to_msec() / 1e3

    def _follow(self) -> None:
        cmd, left = self._endpoint.command(time.monotonic())
        if cmd is not None and left > 0:
            if self._mode is not DriverMode.RUNNING:
                self._tripped = False
                self._set_mode(DriverMode.RUNNING)
            if self._gripper is not None:
                self._gripper.set_closed(cmd.gripper > 0.5)
            self._send(self._guard(cmd.dq, max(left, self._dt)), left)
            return
        if self._mode is DriverMode.RUNNING:
            assert cmd is not None
            log.info("command watchdog: no command for %.0f ms, stopping", cmd.effective_ttl * 1e3)
            self._tripped = True
            self._set_mode(DriverMode.STOPPING)
            self._send(np.zeros(N_JOINTS), 0.0)
        if self._mode is DriverMode.STOPPING and np.all(np.abs(self._dq_d) < REST_VELOCITY):
            self._set_mode(DriverMode.STOPPED)

    def _guard(self, dq: np.ndarray, horizon_s: float) -> np.ndarray:
        """Clamp to the velocity limits and slow joints near a position limit so that they
        stop ``margin_rad`` inside it, even if this target were held for ``horizon_s``."""
        lim = self.limits
        v = np.clip(dq, -lim.dq_max, lim.dq_max)
        lo = lim.q_min + self.config.margin_rad
        hi = lim.q_max - self.config.margin_rad
        room_up = np.maximum(hi - self._q, 0.0)
        room_down = np.maximum(self._q - lo, 0.0)
        a = 0.5 * lim.ddq_max  # brake at half the acceleration limit: the jerk limit needs room
        v_up = np.minimum(np.sqrt(2.0 * a * room_up), room_up / horizon_s)
        v_down = np.minimum(np.sqrt(2.0 * a * room_down), room_down / horizon_s)
        return np.clip(v, -v_down, v_up)

    def _send(self, dq: np.ndarray, hold_s: float) -> None:
        """Have franky follow ``dq`` for ``hold_s`` seconds, then ramp to zero by itself."""
        zero = franky.JointVelocityWaypoint(np.zeros(N_JOINTS))
        hold = franky.Duration(int(hold_s * 1e3))
        waypoints = (
            [
                franky.JointVelocityWaypoint(
                    dq, hold_target_duration=hold, max_total_duration=hold
                ),
                zero,
            ]
            if hold_s >= 1e-3 and np.any(dq != 0.0)
            else [zero]
        )
        self._robot.move(franky.JointVelocityWaypointMotion(waypoints), asynchronous=True)
        self._moving = True
        self.stats.motions_sent += 1

    def _ramp_to_rest(self) -> bool:
        """Bring any velocity motion to rest under the limits, keep publishing states;
        True once franky holds no motion of ours."""
        if self._moving:
            self._send(np.zeros(N_JOINTS), 0.0)
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while time.monotonic() < deadline:
            if self._robot.join_motion(timeout=self._dt):
                self._moving = False
                return True
            self._read_state()
            self._publish_state()
        return False

    def _fault(self, exc: BaseException) -> None:
        self._last_error = _error_text(exc)
        self.stats.faults += 1
        log.error("FAULT: %s", self._last_error)
        self._set_mode(DriverMode.FAULT)
        self._endpoint.forget_commands()
        with contextlib.suppress(Exception):
            self._robot.stop()
        self._moving = False

    def _set_mode(self, mode: DriverMode) -> None:
        if mode is not self._mode:
            self._mode = mode
            self._publish_status()

    # ------------------------------------------------------------ resets

    def _serve_resets(self) -> None:
        while True:
            try:
                job = self._resets.get_nowait()
            except queue.Empty:
                return
            try:
                self._do_reset(job)
            except Exception as exc:
                self._fault(exc)
                job.ok, job.message = False, self._last_error
            job.episode = self._episode
            job.done.set()
            self._publish_status()

    def _do_reset(self, job: ResetJob) -> None:
        if self._mode is DriverMode.FAULT:
            if not job.recover:
                job.ok = False
                job.message = (
                    f"driver in FAULT ({self._last_error}); a reset with "
                    '{"recover": true} recovers'
                )
                return
            log.info("recovering from: %s", self._last_error)
            if not self._robot.recover_from_errors():
                raise FrankaError("libfranka's automatic error recovery failed")
            self._last_error = ""
            self._mode = DriverMode.IDLE
        if not self._ramp_to_rest():
            raise FrankaError(f"the arm did not come to rest within {STOP_TIMEOUT_S} s")
        if self._gripper is not None:
            self._gripper.set_closed(False)
        factor = self.config.reset_dynamics
        move_s = move_time_s(self._q, job.q, *self._motion_limits, factor)
        motion = franky.JointMotion(job.q, relative_dynamics_factor=factor)
        self._robot.move(motion, asynchronous=True)
        self._await(
            lambda: self._robot.join_motion(timeout=self._dt),
            reset_time_bound_s(move_s),
            f"the reset motion (a {move_s:.2f} s move at dynamics factor {factor})",
        )
        # The gripper opened meanwhile; the reply waits for it too.
        if self._gripper is not None:
            gripper = self._gripper
            self._await(
                lambda: gripper.settled.wait(self._dt),
                reset_time_bound_s(GRIPPER_TRAVEL_M / self.config.gripper_speed),
                "the gripper's opening",
            )
        # The motion ends where it was commanded to; the measured joints settle after it.
        settle = time.monotonic() + SETTLE_S
        while True:
            self._read_state()
            self._publish_state()
            error = float(np.max(np.abs(self._q - job.q)))
            if error <= REACHED_RAD or time.monotonic() > settle:
                break
            time.sleep(self._dt)
        commanded = float(np.max(np.abs(self._q_d - job.q)))
        if commanded > 1e-3 or error > TRACKING_RAD:
            raise FrankaError(
                f"the reset motion ended {error:.3f} rad from its target "
                f"(commanded {commanded:.4f} rad from it)"
            )
        self._endpoint.forget_commands()
        self._tripped = False
        self._episode += 1
        self.stats.resets += 1
        self._mode = DriverMode.IDLE
        job.ok = True
        where = "home" if np.array_equal(job.q, self._home) else "the requested q"
        job.message = f"at {where} (within {error:.3f} rad)"

    def _await(self, done: Callable[[], bool], bound_s: float, what: str) -> None:
        """Call ``done`` (which waits up to one control period) until it is true, publishing
        joint states meanwhile. Raises :class:`FrankaError` once ``bound_s`` of the robot's
        clock passed, or that clock stood still for ``CLOCK_STALL_S`` of wall time."""
        start = self._robot_time_s
        last, last_wall = start, time.monotonic()
        while not done():
            self._read_state()
            self._publish_state()
            now = time.monotonic()
            if self._robot_time_s > last:
                last, last_wall = self._robot_time_s, now
            elif now - last_wall > CLOCK_STALL_S:
                with contextlib.suppress(Exception):
                    self._robot.stop()
                raise FrankaError(f"the robot's clock stood still for {CLOCK_STALL_S} s")
            if self._robot_time_s - start > bound_s:
                with contextlib.suppress(Exception):
                    self._robot.stop()
                raise FrankaError(f"{what} did not end within {bound_s:.1f} s of robot time")

    # ------------------------------------------------------------ publishing

    def _publish_state(self) -> None:
        width = self._gripper.width if self._gripper is not None else 0.0
        self._endpoint.publish_state(time.monotonic() - self._t0, self._q, self._dq, width)

    def _publish_status(self) -> None:
        self._endpoint.publish_status(
            time.monotonic() - self._t0,
            self._mode,
            self._tripped,
            self._episode,
            self._last_error,
        )

    # ------------------------------------------------------------ Zenoh threads

    def _on_reset(self, request: ResetRequest) -> ResetReply:
        try:
            job = parse_reset(request.scene, self.limits, self._home, self.config.margin_rad)
        except ProtocolError as exc:  # every bad request gets its error reply
            return ResetReply(seq=request.seq, ok=False, episode=self._episode, message=str(exc))
        self._resets.put(job)
        # The control loop bounds the reset itself (from its distance); this thread waits
        # for it as long as the loop runs.
        while not job.done.wait(0.05):
            if not self._serving.is_set():
                job.message = "the driver stopped before it served the reset"
                break
        return ResetReply(seq=request.seq, ok=job.ok, episode=job.episode, message=job.message)
