"""The on-robot loop, one policy tick at a time:

    observe -> policy -> Ruckig (controller thread) -> publish -> log

at the policy rate stored in the model's metadata, on the newest features of each camera,
which its own thread encodes as each frame arrives (``civil.runtime.encoding``: the two
cameras at once, and an encoder slower than a tick ages the features instead of delaying
the tick). The ticks' phase follows the static camera's features (a few milliseconds
after they are ready; ``LoopConfig.phase_step_periods``), so the target is set on a frame
about one encoding old, not at a random phase to the camera. Anything unsafe raises
:class:`SafetyStop`; the caller stops the arm under the jerk limits and exits non-zero.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from civil.runtime.cameras import Camera, Frame
from civil.runtime.controller import ArmController
from civil.runtime.encoding import CameraEncoder, Encoded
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
    # The ticks keep the policy's period, their phase follows the static camera's features:
    # each tick moves by at most this share of a period toward falling ``feature_lag_s``
    # after new features are ready (0: a fixed phase, wherever the loop started, and no
    # wait), and a tick that finds no static features newer than its last tick's waits up to
    # ``feature_wait_periods`` of a period for them (features a little late, not a period).
    phase_step_periods: float = 0.1
    feature_lag_s: float = 0.004
    feature_wait_periods: float = 0.3

    def __post_init__(self) -> None:
        for name in ("max_episode_s", "stale_periods", "ready_timeout_s", "action_timeout_periods"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LoopConfig.{name} must be positive, got {getattr(self, name)}")
        if self.miss_streak < 1:
            raise ValueError(f"LoopConfig.miss_streak must be >= 1, got {self.miss_streak}")
        if not 0 <= self.phase_step_periods <= 0.5:
            raise ValueError(
                f"LoopConfig.phase_step_periods must be in [0, 0.5], got {self.phase_step_periods}"
            )
        for name in ("feature_lag_s", "feature_wait_periods"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LoopConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.feature_wait_periods >= 0.5:
            raise ValueError(
                f"LoopConfig.feature_wait_periods must be below 0.5, got {self.feature_wait_periods}"
            )


def phase_correction(
    tick_at: float, ready: float, interval: float, lag: float, max_step: float
) -> float:
    """How much earlier (s; negative: later) to tick than ``tick_at`` to fall ``lag`` after
    features expected ready every ``interval`` s from ``ready``: toward the nearer of the
    two such instants around it, by at most ``max_step``."""
    d = (tick_at - ready - lag) % interval
    if d >= interval / 2:
        d -= interval
    return float(np.clip(d, -max_step, max_step))


@dataclass
class LoopStats:
    steps: int = 0
    deadline_misses: int = 0
    tick_ms: list[float] = field(default_factory=list)  # observe .. target set, per tick
    # Per tick: frame_age (the newest static frame), feature_age (the static frame the
    # tick's features came from), policy, publish, frame_to_target (that frame's arrival
    # to the target set); per encoded frame the tick used: encode_static, encode_ego.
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
        self.encoders: tuple[CameraEncoder[StaticFeatures], CameraEncoder[np.ndarray]] = (
            CameraEncoder(cameras["static"], policy.encode_static),
            CameraEncoder(cameras["ego"], policy.encode_ego),
        )

    def close(self) -> None:
        """Stop the encoder threads."""
        for e in self.encoders:
            e.close()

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

    @staticmethod
    def _show(shown: dict[str, int], name: str, frames: dict[str, Frame]) -> np.ndarray | None:
        """The camera's frame for the telemetry, once per frame (None when already sent)."""
        f = frames[name]
        if f.seq == shown[name]:
            return None
        shown[name] = f.seq
        return f.pixels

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

    def _features(
        self, now: float, wait_for: dict[str, Frame] | None
    ) -> tuple[Encoded[StaticFeatures], Encoded[np.ndarray]]:
        """Each camera's newest features; with ``wait_for`` (an episode's first tick: the
        frames it observed) those of these frames or newer, waited for. Features from a
        frame older than the stale limit stop the arm, as stale frames do."""
        out = []
        try:
            for name, enc in zip(("static", "ego"), self.encoders, strict=True):
                got = (
                    enc.latest()
                    if wait_for is None
                    else enc.wait_for(wait_for[name], self.config.ready_timeout_s)
                )
                if got is None or now - got.frame.received > self.stale_s:
                    age = (
                        "none" if got is None else f"{(now - got.frame.received) * 1e3:.0f} ms old"
                    )
                    raise SafetyStop(
                        "stale_camera",
                        f"camera {name!r}: no features of a fresh frame ({age}, limit "
                        f"{self.stale_s * 1e3:.0f} ms)",
                    )
                out.append(got)
        except ModelOutputError as exc:
            raise SafetyStop("model_nan", str(exc)) from None
        return out[0], out[1]

    def _phase_shift(self, tick_at: float) -> float:
        """How much earlier than ``tick_at`` the next tick goes (s): see
        :attr:`LoopConfig.phase_step_periods`."""
        if self.config.phase_step_periods == 0:
            return 0.0
        timing = self.encoders[0].timing()
        if timing is None:
            return 0.0
        shift = phase_correction(
            tick_at,
            *timing,
            self.config.feature_lag_s,
            self.config.phase_step_periods * self.period,
        )
        self.stats.add_stage("phase_shift", shift * 1e3)
        return shift

    def _wait_for_static_features(self, used: float, now: float) -> float:
        """Up to :attr:`LoopConfig.feature_wait_periods` of a period for static features of
        a frame newer than the last tick's (arrived at ``used``); the time after it."""
        try:
            self.encoders[0].wait_newer(used, self.config.feature_wait_periods * self.period)
        except ModelOutputError:
            return now  # raised again where the tick reads the features
        after = time.monotonic()
        self.stats.add_stage("feature_wait", (after - now) * 1e3)
        return after

    def _episode(self, episode: int) -> EpisodeOutcome:
        self.policy.reset()
        used = {"static": float("-inf"), "ego": float("-inf")}  # arrival of the frames used
        shown = {"static": -1, "ego": -1}  # the frames sent to the telemetry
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
            if steps > 0 and self.config.phase_step_periods > 0:
                now = self._wait_for_static_features(used["static"], now)
            # observe
            state = self._state(now)
            frames = {name: self._frame(name, now) for name in ("static", "ego")}
            t_obs = time.perf_counter()
            static_e, ego_e = self._features(now, frames if steps == 0 else None)
            t_feat = time.perf_counter()
            encoded = {}  # the encoders' times on the frames this tick uses first
            for name, e in (("static", static_e), ("ego", ego_e)):
                if e.frame.received != used[name]:
                    used[name] = e.frame.received
                    encoded[f"encode_{name}"] = e.encode_ms
                    # the frame's arrival to its features ready: waiting for the thread,
                    # then the encoder
                    encoded[f"ready_{name}"] = (e.ready - e.frame.received) * 1e3
            try:
                # policy
                x = np.append(state.q, state.gripper_width).astype(np.float32)
                self.policy.push(x, static_e.features, ego_e.features)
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
                "feature_age": (now - static_e.frame.received) * 1e3,
                "policy": (t_pol - t_feat) * 1e3,
                "publish": (t_pub - t_pol) * 1e3,
                "frame_to_target": (time.monotonic() - static_e.frame.received) * 1e3,
            }
            stages.update(encoded)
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
                    markers_cam=static_e.features.markers.reshape(-1, 6)[:, :3]
                    if self._n_markers
                    else np.zeros((0, 3)),
                    latency_ms=stages,
                    deadline_missed=missed,
                    static_image=self._show(shown, "static", frames),
                    ego_image=self._show(shown, "ego", frames),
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
            scheduled += self.period - self._phase_shift(scheduled + self.period)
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
