"""The on-robot loop, one policy tick at a time:

    observe -> encode -> policy -> Ruckig (controller thread) -> publish -> log

at the policy rate stored in the model's metadata. Anything unsafe raises
:class:`SafetyStop`; the caller stops the arm under the jerk limits and exits non-zero.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from civil.runtime.cameras import Camera
from civil.runtime.controller import ArmController
from civil.runtime.policy import ModelOutputError, PolicyRunner, StaticFeatures
from civil.runtime.protocol import DriverMode, DriverStatus, JointState
from civil.runtime.telemetry import Event, Telemetry, Tick
from civil.runtime.transport import Latest

log = logging.getLogger(__name__)


class SafetyStop(RuntimeError):
    """The loop must stop the arm. ``reason`` is the summary's ``stopped_by``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


@dataclass(frozen=True)
class LoopConfig:
    max_episode_s: float = 20.0
    stale_periods: float = 5.0  # frames or states older than this many policy periods stop the arm
    miss_streak: int = 5  # this many missed deadlines in a row stop the arm
    ready_timeout_s: float = 10.0  # for the first state and frames of an episode
    # The controller thread stops the arm when the policy set no target for this many
    # policy periods (a tick that hangs), whatever the loop does.
    action_timeout_periods: float = 3.0

    def __post_init__(self) -> None:
        for name in ("max_episode_s", "stale_periods", "ready_timeout_s", "action_timeout_periods"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LoopConfig.{name} must be positive, got {getattr(self, name)}")
        if self.miss_streak < 1:
            raise ValueError(f"LoopConfig.miss_streak must be >= 1, got {self.miss_streak}")


@dataclass
class LoopStats:
    steps: int = 0
    deadline_misses: int = 0
    tick_ms: list[float] = field(default_factory=list)  # observe .. target set, per tick
    jitter_ms: list[float] = field(default_factory=list)  # |actual - scheduled| tick start
    stage_ms: dict[str, list[float]] = field(default_factory=dict)

    def add_stage(self, name: str, ms: float) -> None:
        self.stage_ms.setdefault(name, []).append(ms)


@dataclass(frozen=True)
class EpisodeOutcome:
    success: bool
    steps: int
    seconds: float


class PolicyLoop:
    def __init__(
        self,
        policy: PolicyRunner,
        cameras: dict[str, Camera],
        controller: ArmController,
        states: Latest[JointState],
        status: Latest[DriverStatus],
        telemetry: Telemetry,
        config: LoopConfig,
        stop_requested: threading.Event,
        driver_alive: Callable[[], bool],
    ) -> None:
        missing = {"static", "ego"} - set(cameras)
        if missing:
            raise ValueError(f"the model needs cameras {sorted(missing)}")
        self.policy = policy
        self.cameras = cameras
        self.controller = controller
        self.states = states
        self.status = status
        self.telemetry = telemetry
        self.config = config
        self.stop_requested = stop_requested
        self.driver_alive = driver_alive
        self.period = 1.0 / policy.meta.policy_rate_hz
        self.stale_s = config.stale_periods * self.period
        self.stats = LoopStats()
        self.t0 = time.monotonic()
        n = policy.meta.marker_dim // 6
        self._n_markers = n

    # ------------------------------------------------------------ checks

    def _check_alive(self) -> None:
        if self.stop_requested.is_set():
            raise SafetyStop("signal", "stopped by signal")
        if not self.driver_alive():
            raise SafetyStop("driver_lost", "the driver disappeared")

    def _check_driver(self, episode: int) -> DriverStatus | None:
        """The driver's status for this episode; a FAULT, or a stop the runtime did not ask
        for (its watchdog's, or any other), ends the episode."""
        status, _ = self.status.get()
        if status is None or status.episode != episode:
            return status
        error = f": {status.last_error}" if status.last_error else ""
        if status.mode is DriverMode.FAULT:
            raise SafetyStop("driver_fault", f"the driver reports FAULT{error}")
        if status.mode in (DriverMode.STOPPING, DriverMode.STOPPED):
            if status.watchdog_tripped:
                raise SafetyStop(
                    "driver_watchdog",
                    f"the driver's command watchdog stopped the arm ({status.mode.name}){error}",
                )
            raise SafetyStop(
                "driver_stopped", f"the driver stopped the arm unasked ({status.mode.name}){error}"
            )
        return status

    def _check_controller(self) -> None:
        fault = self.controller.fault
        if fault is not None:
            raise SafetyStop(fault.reason, fault.detail)

    def _state(self, now: float) -> JointState:
        state, received = self.states.get()
        if state is None or now - received > self.stale_s:
            age = "none received" if state is None else f"{(now - received) * 1e3:.0f} ms old"
            raise SafetyStop(
                "stale_state", f"joint states stale ({age}, limit {self.stale_s * 1e3:.0f} ms)"
            )
        return state

    def _frame(self, name: str, now: float):
        frame = self.cameras[name].latest()
        if frame is None or now - frame.received > self.stale_s:
            age = "none received" if frame is None else f"{(now - frame.received) * 1e3:.0f} ms old"
            raise SafetyStop(
                "stale_camera",
                f"camera {name!r} frames stale ({age}, limit {self.stale_s * 1e3:.0f} ms)",
            )
        return frame

    def wait_ready(self, episode: int, after_driver_time: float = -1.0) -> None:
        """Block until a joint state and both cameras' frames newer than a driver time."""
        deadline = time.monotonic() + self.config.ready_timeout_s
        while time.monotonic() < deadline:
            self._check_alive()
            self._check_driver(episode)
            state, _ = self.states.get()
            frames = [c.latest() for c in self.cameras.values()]
            if (
                state is not None
                and state.time >= after_driver_time
                and all(f is not None and f.capture_time >= after_driver_time for f in frames)
            ):
                return
            time.sleep(0.01)
        never = [name for name, c in self.cameras.items() if c.latest() is None]
        if never:
            raise SafetyStop(
                "no_camera",
                f"no frame from camera(s) {never} (the model's cameras) within "
                f"{self.config.ready_timeout_s:.0f} s",
            )
        raise SafetyStop(
            "stale_camera",
            f"no fresh joint state and camera frames within {self.config.ready_timeout_s:.0f} s",
        )

    # ------------------------------------------------------------ the episode

    def run_episode(self, episode: int) -> EpisodeOutcome:
        """One episode from the robot's reset: the controller starts as the reset left it
        (``app.reset_robot``: at rest, the gripper as the scenario set it)."""
        self.controller.begin_episode(
            self.config.action_timeout_periods * self.period,
            time.monotonic() + self.config.max_episode_s,
        )
        try:
            return self._episode(episode)
        finally:
            self.controller.end_episode()

    def _episode(self, episode: int) -> EpisodeOutcome:
        self.policy.reset()
        last_seq = {"static": -1, "ego": -1}
        static_f: StaticFeatures | None = None
        ego_f: np.ndarray | None = None
        streak = 0
        start = time.monotonic()
        scheduled = start
        steps = 0
        self.telemetry.put(Event(start - self.t0, f"episode {episode} start", episode=episode))
        success = False
        while True:
            now = time.monotonic()
            self.stats.jitter_ms.append(abs(now - scheduled) * 1e3)
            self._check_alive()
            self._check_controller()
            # observe
            state = self._state(now)
            frames = {name: self._frame(name, now) for name in ("static", "ego")}
            t_obs = time.perf_counter()
            # encode, once per new frame
            new_static = frames["static"].seq != last_seq["static"]
            new_ego = frames["ego"].seq != last_seq["ego"]
            try:
                if new_static or static_f is None:
                    static_f = self.policy.encode_static(frames["static"].pixels)
                    last_seq["static"] = frames["static"].seq
                if new_ego or ego_f is None:
                    ego_f = self.policy.encode_ego(frames["ego"].pixels)
                    last_seq["ego"] = frames["ego"].seq
                t_enc = time.perf_counter()
                # policy
                x = np.append(state.q, state.gripper_width).astype(np.float32)
                self.policy.push(x, static_f, ego_f)
                action = self.policy.act()
            except ModelOutputError as exc:
                raise SafetyStop("model_nan", str(exc)) from None
            t_pol = time.perf_counter()
            # Ruckig + publish happen on the controller thread from this target
            self.controller.set_target(action[:7], float(action[7]))
            self._check_controller()
            t_pub = time.perf_counter()
            steps += 1
            self.stats.steps += 1
            tick_ms = (t_pub - t_obs) * 1e3
            self.stats.tick_ms.append(tick_ms)
            stages = {
                "frame_age": (now - frames["static"].received) * 1e3,
                "encode": (t_enc - t_obs) * 1e3,
                "policy": (t_pol - t_enc) * 1e3,
                "publish": (t_pub - t_pol) * 1e3,
            }
            for k, v in stages.items():
                self.stats.add_stage(k, v)
            missed = time.monotonic() - scheduled > self.period
            streak = streak + 1 if missed else 0
            self.stats.deadline_misses += int(missed)
            # log
            self.telemetry.put(
                Tick(
                    time=now - self.t0,
                    tick=self.stats.steps,
                    q=state.q,
                    gripper_width=state.gripper_width,
                    target=action[:7],
                    commanded=self.controller.velocity,
                    gripper_command=float(action[7]),
                    markers_cam=static_f.markers.reshape(-1, 6)[:, :3]
                    if self._n_markers
                    else np.zeros((0, 3)),
                    latency_ms=stages,
                    deadline_missed=missed,
                    static_image=frames["static"].pixels if new_static else None,
                    ego_image=frames["ego"].pixels if new_ego else None,
                    episode_tick=steps,
                )
            )
            if streak >= self.config.miss_streak:
                raise SafetyStop("deadline_misses", f"{streak} policy deadlines missed in a row")
            status = self._check_driver(episode)
            if status is not None and status.episode == episode and status.success:
                success = True
                break
            if now - start >= self.config.max_episode_s:
                break
            scheduled += self.period
            delay = scheduled - time.monotonic()
            if delay > 0:
                self.stop_requested.wait(delay)
            else:
                scheduled = time.monotonic()  # behind: start the next tick now, do not burst
        seconds = time.monotonic() - start
        self.telemetry.put(
            Event(
                time.monotonic() - self.t0,
                f"episode {episode} {'success' if success else 'time limit'} after {steps} steps",
                episode=episode,
                success=success,
            )
        )
        return EpisodeOutcome(success=success, steps=steps, seconds=seconds)
