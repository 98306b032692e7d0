"""A whole run: driver, cameras, model, controller, telemetry, episodes, and the summary.
``civil-run`` and ``civil-eval`` are thin commands over :func:`run`."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from civil.runtime.cameras import Camera, OpenCVCamera, ZenohCamera
from civil.runtime.controller import ArmController, ControllerConfig
from civil.runtime.loop import LoopConfig, PolicyLoop, SafetyStop
from civil.runtime.model_dir import ModelDirError
from civil.runtime.policy import PolicyRunner
from civil.runtime.protocol import (
    DriverStatus,
    JointState,
    Keys,
    ProtocolError,
    ResetReply,
    ResetRequest,
    parse_document,
)
from civil.runtime.telemetry import Event, Telemetry, TelemetrySettings
from civil.runtime.transport import (
    DEFAULT_ENDPOINT,
    Latest,
    TransportError,
    ZenohSettings,
    free_endpoint,
    open_client_session,
)

log = logging.getLogger(__name__)

SHIPPED_MODEL = Path(__file__).parent / "models" / "pick"


class RunError(RuntimeError):
    """The run cannot start or go on (one line for the user)."""


@dataclass(frozen=True)
class RunSettings:
    model: Path = SHIPPED_MODEL
    robot: str = "sim"  # "sim": start a civil-sim driver; anything else: attach to that robot name
    attach: bool = False
    task: str | None = None  # default: the model's task
    episodes: int = 1
    seed: int = 0
    split: str = "test"
    scenarios: Path | None = None
    rerun: TelemetrySettings = field(default_factory=TelemetrySettings)
    zenoh_endpoint: str | None = None
    zenoh_config: Path | None = None
    cameras: tuple[tuple[str, int | str], ...] = ()  # OpenCV sources; default: the driver's streams
    loop: LoopConfig = field(default_factory=LoopConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    threads: int = 1
    # civil-eval only: an episode stopped by a timing fault (see RETRIABLE) is run again
    # from its reset, at most this many times in the whole run. The arm still stops under
    # the jerk limits first, and every retry is recorded in the summary.
    retries: int = 0

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")
        if not 0 <= self.seed <= 2**32 - 1 - self.episodes:
            raise ValueError(f"--seed must be from 0 to 2^32 - 1 - episodes, got {self.seed}")
        if self.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {self.threads}")


# Safety stops that say the machine fell behind (a stale camera or joint state, missed
# deadlines, late actions or commands), not that the policy or the robot did something wrong: on a loaded machine
# they come and go. A driver that is gone, a signal or a NaN from the model end the run.
RETRIABLE = (
    "stale_state",
    "stale_camera",
    "deadline_misses",
    "stale_action",  # a policy tick that took more than a few periods
    "command_gap",  # the controller thread sent nothing for longer than the ttl
    "driver_watchdog",  # the driver heard nothing for longer than the ttl
)


def _target_xy(scenario: dict[str, Any]) -> list[float] | None:
    """Where a scenario (the driver's reset reply) puts its target object on the table;
    None if the reply does not say (another driver's reply, a scene without the target)."""
    scene = scenario.get("scene")
    objects = scene.get("objects") if isinstance(scene, dict) else None
    for obj in objects if isinstance(objects, list) else []:
        if not isinstance(obj, dict) or obj.get("name") != scenario.get("target"):
            continue
        pos = obj.get("position")
        if (
            isinstance(pos, list)
            and len(pos) >= 2
            and all(isinstance(v, float | int) for v in pos[:2])
        ):
            return [float(pos[0]), float(pos[1])]
    return None


@dataclass
class Summary:
    episodes: int = 0
    successes: int = 0
    steps: int = 0
    deadline_misses: int = 0
    commands_sent: int = 0
    command_gaps: int = 0  # gaps between commands longer than their ttl (see docs/protocol.md)
    command_gap_ms_max: float | None = None
    telemetry_dropped: int = 0
    stopped_by: str | None = None
    stop_detail: str = ""
    task: str = ""  # the task the scenarios were drawn from (--task, else the model's)
    retried: list[dict[str, Any]] = field(default_factory=list)  # episodes run again, and why
    per_episode: list[dict[str, Any]] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    jitter_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, list[float]] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        def pct(values: list[float], q: float) -> float | None:
            return float(np.percentile(values, q)) if values else None

        seen = [e for e in self.per_episode if e.get("seen") is True]
        unseen = [e for e in self.per_episode if e.get("seen") is False]
        out: dict[str, Any] = {
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.successes / self.episodes if self.episodes else None,
            "seen_success_rate": sum(e["success"] for e in seen) / len(seen) if seen else None,
            "unseen_success_rate": sum(e["success"] for e in unseen) / len(unseen)
            if unseen
            else None,
            "seen_episodes": len(seen),
            "unseen_episodes": len(unseen),
            "steps": self.steps,
            "policy_tick_ms_p50": pct(self.tick_ms, 50),
            "policy_tick_ms_p99": pct(self.tick_ms, 99),
            "loop_jitter_ms_p99": pct(self.jitter_ms, 99),
            "deadline_misses": self.deadline_misses,
            "commands_sent": self.commands_sent,
            "command_gaps": self.command_gaps,
            "command_gap_ms_max": self.command_gap_ms_max,
            "telemetry_dropped": self.telemetry_dropped,
            "stopped_by": self.stopped_by,
            "retried": len(self.retried),
            "retried_by": sorted({r["reason"] for r in self.retried}),
        }
        for stage, values in self.stage_ms.items():
            out[f"{stage}_ms_p50"] = pct(values, 50)
            out[f"{stage}_ms_p99"] = pct(values, 99)
        return out


class SimDriverProcess:
    """A civil-sim driver we start and stop."""

    def __init__(self, robot: str, endpoint: str, zenoh_config: Path | None) -> None:
        cmd = [
            sys.executable,
            "-m",
            "civil.sim_robot.cli",
            "--robot",
            robot,
            "--zenoh-endpoint",
            endpoint,
        ]
        if zenoh_config is not None:
            cmd += ["--zenoh-config", str(zenoh_config)]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ},
        )

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def error_tail(self) -> str:
        if self.proc.poll() is None or self.proc.stderr is None:
            return ""
        return (
            self.proc.stderr.read().decode(errors="replace").strip().splitlines()[-1:][0]
            if self.proc.stderr
            else ""
        )


def scenario_requests(settings: RunSettings, task: str) -> Iterator[str]:
    """The reset documents, one per episode: scenarios from a file, or the driver samples
    them from the task's split (``{"sample": ...}``)."""
    if settings.scenarios is not None:
        try:
            doc = json.loads(Path(settings.scenarios).read_text())
            items = doc["scenarios"]
            if not isinstance(items, list) or not items:
                raise TypeError
        except FileNotFoundError:
            raise RunError(f"{settings.scenarios}: no such scenario file") from None
        except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError):
            raise RunError(
                f'{settings.scenarios}: expected {{"format": 1, "scenarios": [...]}}'
            ) from None
        for i in range(settings.episodes):
            yield json.dumps(items[i % len(items)])
        return
    for i in range(settings.episodes):
        yield json.dumps(
            {"sample": {"task": task, "split": settings.split, "seed": settings.seed + i}}
        )


def _reset(session: zenoh.Session, keys: Keys, doc: str, seq: int) -> ResetReply:
    replies = list(
        session.get(keys.reset, payload=ResetRequest(seq=seq, scene=doc).encode(), timeout=15.0)
    )
    if not replies or replies[0].ok is None:
        raise SafetyStop("driver_lost", "the driver did not answer the reset request")
    try:
        reply = ResetReply.decode(replies[0].ok.payload.to_bytes())
    except ProtocolError as exc:
        raise RunError(f"malformed reset reply: {exc}") from None
    if not reply.ok:
        raise RunError(f"the driver refused the scenario: {reply.message}")
    return reply


# A reset reply's scenario: the fields the runtime reads, and the JSON types they may have.
_SCENARIO_FIELDS: dict[str, tuple[type, ...]] = {
    "task": (str,),
    "split": (str,),
    "seed": (int,),
    "seen": (bool,),
    "target": (str,),
    "in_gripper": (str,),
    "scene": (dict,),
}


def scenario_of(reply: ResetReply) -> dict[str, Any]:
    """The scenario a successful reset reply says it loaded (docs/protocol.md, RESET_REPLY):
    a message that begins with ``{`` is one JSON object whose known fields have their
    documented types (null allowed); any other message is a confirmation, and says none."""
    if not reply.message.startswith("{"):
        return {}
    try:
        doc = parse_document(reply.message, "the reset reply's scenario")
    except ProtocolError as exc:
        raise RunError(f"malformed reset reply: {exc}") from None
    if not isinstance(doc, dict):
        raise RunError("malformed reset reply: its scenario is not one JSON object")
    for name, types in _SCENARIO_FIELDS.items():
        value = doc.get(name)
        bad_int = name == "seed" and isinstance(value, bool)
        if value is not None and (not isinstance(value, types) or bad_int):
            raise RunError(
                f"malformed reset reply: scenario field {name!r} must be "
                f"{' or '.join(t.__name__ for t in types)} or null, got {value!r:.60}"
            )
    return doc


def reset_robot(
    session: zenoh.Session, keys: Keys, controller: ArmController, doc: str, seq: int
) -> tuple[ResetReply, dict[str, Any]]:
    """Reset the robot to a scenario with the controller silent, and leave the controller
    holding the gripper as the reset set it. Returns the reply and the scenario drawn
    (empty for a plain scene).

    Every command carries the gripper's state, and the driver follows it; a controller
    still streaming the last episode's gripper across the reset would open the gripper
    on an object the scenario puts in it (stack's red block), or close it on nothing.
    """
    with controller.silent():
        reply = _reset(session, keys, doc, seq)
        meta = scenario_of(reply)
        controller.reset(gripper_closed=bool(meta.get("in_gripper")))
    return reply, meta


def run(
    settings: RunSettings,
    stop: threading.Event | None = None,
    on_episode: Callable[[Summary], None] | None = None,
) -> Summary:
    """Run episodes; on any safety stop the arm is stopped and ``stopped_by`` says why.
    ``on_episode`` is called with the summary after each finished episode (progress)."""
    stop = stop or threading.Event()
    summary = Summary()
    settings.rerun.check()
    try:
        policy = PolicyRunner(settings.model, threads=settings.threads)
    except ModelDirError as exc:
        raise RunError(f"model refused: {exc}") from None
    task = settings.task or policy.meta.task
    summary.task = task
    if task != policy.meta.task:
        log.warning("the model was trained on %r, running it on %r", policy.meta.task, task)
    requests = list(scenario_requests(settings, task))
    driver: SimDriverProcess | None = None
    robot = "franka" if settings.robot == "sim" else settings.robot
    keys = Keys(robot)
    endpoint = settings.zenoh_endpoint or (
        DEFAULT_ENDPOINT if settings.attach or settings.robot != "sim" else free_endpoint()
    )
    if settings.robot == "sim" and not settings.attach:
        driver = SimDriverProcess(robot, endpoint, settings.zenoh_config)
    telemetry: Telemetry | None = None
    cameras: dict[str, Camera] = {}
    controller: ArmController | None = None
    session: zenoh.Session | None = None
    try:
        try:
            session = open_client_session(
                ZenohSettings(
                    endpoint=endpoint, config_file=settings.zenoh_config, connect_timeout_s=20.0
                )
            )
        except TransportError as exc:
            raise RunError(str(exc)) from None
        states = Latest(session, keys.state, JointState.decode)
        status = Latest(session, keys.status, DriverStatus.decode)
        alive = threading.Event()

        def on_alive(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                alive.set()
            else:
                alive.clear()

        token_sub = session.liveliness().declare_subscriber(keys.alive, on_alive, history=True)
        if states.wait(20.0) is None:
            tail = driver.error_tail() if driver else ""
            raise RunError(
                f"no joint states from robot {robot!r} at {endpoint}"
                + (f": {tail}" if tail else "")
            )
        for name, source in settings.cameras:
            cameras[name] = OpenCVCamera(name, source)
        for name in policy.meta.common["cameras"]:  # the model's cameras (model_dir.CAMERAS)
            cameras.setdefault(name, ZenohCamera(session, keys, name))
        static = policy.meta.camera("static")
        telemetry = Telemetry(
            settings.rerun,
            np.asarray(static.K),
            np.asarray(static.world_from_camera) if static.world_from_camera else None,
        )
        controller = ArmController(session, keys, states, settings.controller)
        controller.start()
        loop = PolicyLoop(
            policy,
            cameras,
            controller,
            states,
            status,
            telemetry,
            settings.loop,
            stop,
            alive.is_set,
        )
        try:
            i, resets = 0, 0
            while i < len(requests):
                controller.stop_motion()
                resets += 1
                reply, meta = reset_robot(session, keys, controller, requests[i], seq=resets)
                try:
                    time.sleep(0.05)
                    st, _ = status.get()
                    loop.wait_ready(
                        reply.episode,
                        after_driver_time=st.time
                        if st is not None and st.episode == reply.episode
                        else -1.0,
                    )
                    outcome = loop.run_episode(reply.episode)
                except SafetyStop as exc:
                    if exc.reason == "no_camera":
                        raise RunError(str(exc)) from None  # it cannot start
                    if exc.reason not in RETRIABLE or len(summary.retried) >= settings.retries:
                        raise
                    if not controller.stop_motion():
                        raise SafetyStop(
                            exc.reason, f"{exc}; the arm did not come to rest"
                        ) from None
                    summary.retried.append({"index": i, "reason": exc.reason, "detail": str(exc)})
                    log.warning("episode %d stopped (%s), arm at rest; running it again", i, exc)
                    telemetry.put(
                        Event(
                            time.monotonic() - loop.t0,
                            f"safety stop: {exc}; episode run again",
                            level="WARN",
                        )
                    )
                    continue
                summary.episodes += 1
                summary.successes += int(outcome.success)
                summary.per_episode.append(
                    {
                        "episode": reply.episode,
                        "success": outcome.success,
                        "steps": outcome.steps,
                        "seconds": outcome.seconds,
                        "seen": meta.get("seen"),
                        "seed": meta.get("seed"),
                        "target_xy": _target_xy(meta),
                    }
                )
                log.info(
                    "episode %d: %s in %d steps",
                    i,
                    "success" if outcome.success else "failure",
                    outcome.steps,
                )
                i += 1
                if on_episode is not None:
                    on_episode(summary)
        except SafetyStop as exc:
            summary.stopped_by = exc.reason
            summary.stop_detail = str(exc)
            telemetry.put(Event(time.monotonic() - loop.t0, f"safety stop: {exc}", level="ERROR"))
        except RunError:
            raise  # one line for the user, after the arm stopped (below)
        except Exception as exc:
            summary.stopped_by = "exception"
            summary.stop_detail = f"{type(exc).__name__}: {exc}"
            log.exception("exception in the control loop")
        finally:
            stopped = controller.stop_motion()
            if not stopped and summary.stopped_by is None:
                summary.stopped_by = "exception"
                summary.stop_detail = "the arm did not come to rest"
            telemetry.put(
                Event(
                    time.monotonic() - loop.t0,
                    "run completed"
                    if summary.stopped_by is None
                    else f"run stopped by {summary.stopped_by}: {summary.stop_detail}",
                    level="INFO" if summary.stopped_by is None else "ERROR",
                )
            )
        summary.steps = loop.stats.steps
        summary.deadline_misses = loop.stats.deadline_misses
        summary.tick_ms = loop.stats.tick_ms
        summary.jitter_ms = loop.stats.jitter_ms
        summary.stage_ms = loop.stats.stage_ms
        token_sub.undeclare()
    finally:
        if controller is not None:
            controller.close()
            summary.commands_sent = controller.stats.commands
            summary.command_gaps = controller.stats.command_gaps
            summary.command_gap_ms_max = controller.stats.max_command_gap_s * 1e3
        for cam in cameras.values():
            cam.close()
        if telemetry is not None:
            telemetry.close()
            summary.telemetry_dropped = telemetry.dropped
        if session is not None:
            session.close()
        if driver is not None:
            driver.stop()
    return summary
