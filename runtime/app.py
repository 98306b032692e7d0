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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from civil.runtime.cameras import Camera, OpenCVCamera, ZenohCamera
from civil.runtime.controller import ArmController, ControllerConfig
from civil.runtime.limits import LimitsError, limits_for_robot, query_robot_info
from civil.runtime.loop import EpisodeOutcome, LoopConfig, PolicyLoop, SafetyStop
from civil.runtime.model_dir import ModelDirError
from civil.runtime.policy import PolicyRunner
from civil.runtime.protocol import (
    DriverMode,
    DriverStatus,
    JointState,
    Keys,
    ProtocolError,
    ResetReply,
    ResetRequest,
    parse_document,
)
from civil.runtime.telemetry import (
    EpisodeReset,
    Event,
    Telemetry,
    TelemetrySettings,
)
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
# How long a reset query waits for its reply. Drivers bound their resets themselves
# (civil-franka from the distance to travel, franka/driver.py reset_time_bound_s); this
# only catches a driver that never answers.
RESET_REPLY_S = 60.0
STATUS_WAIT_S = 2.0  # --recover: how long to wait for the driver's first DRIVER_STATUS


class RunError(RuntimeError):
    """The run cannot start or go on (one line for the user)."""


@dataclass(frozen=True)
class FrankaSettings:
    """``--robot NAME --fci-ip HOST``: the civil-franka driver civil-run starts."""

    fci_ip: str
    max_speed: float = 0.25  # of the robot's velocity limits, for first runs on hardware
    realtime: str = "enforce"  # "ignore" on a kernel without real-time scheduling

    def __post_init__(self) -> None:
        if not 0.0 < self.max_speed <= 1.0:
            raise ValueError(f"--max-speed must be in (0, 1], got {self.max_speed}")
        if self.realtime not in ("enforce", "ignore"):
            raise ValueError(f"--realtime must be enforce or ignore, got {self.realtime!r}")


@dataclass(frozen=True)
class RunSettings:
    model: Path = SHIPPED_MODEL
    robot: str = "sim"  # "sim": start a civil-sim driver; anything else: attach to that robot name
    attach: bool = False
    # A driver in FAULT when the run starts is asked to recover (a reset {"recover": true})
    # before the first episode; without it such a driver refuses the first reset.
    recover: bool = False
    franka: FrankaSettings | None = None  # start civil-franka for ``robot`` (not with attach)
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
    # civil-eval only: an episode ended by one of these safety stops (the policy drove the
    # arm there) counts as failed once the arm is at rest, and the run goes on.
    fail_episode_on: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be at least 1, got {self.episodes}")
        if not 0 <= self.seed <= 2**32 - 1 - self.episodes:
            raise ValueError(f"--seed must be from 0 to 2^32 - 1 - episodes, got {self.seed}")
        if self.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {self.threads}")
        if self.franka is not None and (self.robot == "sim" or self.attach):
            raise ValueError(
                "--fci-ip starts civil-franka for a real robot: name it with --robot (not "
                "sim), without --attach"
            )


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
    command_put_errors: int = 0  # commands Zenoh refused to send
    controller_realtime: bool | None = None  # the controller thread ran under SCHED_FIFO
    # What the driver counted, where the runtime started it (--robot sim): commands it
    # received, missed (seq jumps on arrival) and superseded before acting on them.
    driver: dict[str, Any] | None = None
    telemetry_dropped: int = 0
    scene_poses_dropped: int = 0  # malformed SCENE_STATE messages (telemetry only)
    telemetry_delivered: bool = True  # False: the viewer never took the end of the recording
    stopped_by: str | None = None
    stop_detail: str = ""
    recovered_from: str | None = None  # --recover: the FAULT's error the driver left
    task: str = ""  # the task the scenarios were drawn from (--task, else the model's)
    # The encoders' precision as the export recorded it, and for int8 the calibration data.
    model_precision: str = ""
    model_calibration: dict[str, Any] | None = None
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
            "command_put_errors": self.command_put_errors,
            "controller_realtime": self.controller_realtime,
            "driver": self.driver,
            "command_gap_ms_max": self.command_gap_ms_max,
            "telemetry_dropped": self.telemetry_dropped,
            "scene_poses_dropped": self.scene_poses_dropped,
            "stopped_by": self.stopped_by,
            "recovered_from": self.recovered_from,
            "retried": len(self.retried),
            "retried_by": sorted({r["reason"] for r in self.retried}),
            "model_precision": self.model_precision,
            "model_calibration": self.model_calibration,
        }
        for stage, values in self.stage_ms.items():
            out[f"{stage}_ms_p50"] = pct(values, 50)
            out[f"{stage}_ms_p99"] = pct(values, 99)
        return out


# What the summary keeps of a civil-sim driver's statistics.
_DRIVER_COUNTS = (
    "commands_received",
    "commands_missed",
    "commands_superseded",
    "commands_malformed",
    "overruns",
    "real_time_factor",
)


class DriverProcess:
    """A driver we start and stop: civil-sim (``--robot sim``), or civil-franka for a
    Franka at ``fci_ip`` (``--robot NAME --fci-ip HOST``)."""

    def __init__(
        self,
        robot: str,
        endpoint: str,
        zenoh_config: Path | None,
        franka: FrankaSettings | None = None,
    ) -> None:
        module = "civil.sim_robot.cli" if franka is None else "civil.franka.cli"
        cmd = [
            sys.executable,
            "-m",
            module,
            "--robot",
            robot,
            "--zenoh-endpoint",
            endpoint,
            "--json",  # its statistics, one line on stdout when it stops
        ]
        if franka is not None:
            cmd += ["--fci-ip", franka.fci_ip, "--max-speed", str(franka.max_speed)]
            cmd += ["--realtime", franka.realtime]
        if zenoh_config is not None:
            cmd += ["--zenoh-config", str(zenoh_config)]
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env={**os.environ},
        )

    def stop(self) -> dict[str, Any] | None:
        """Stop the driver; its statistics (``DriverStats.summary``), None if it printed
        none (killed, or it had died)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is None:
            return None
        lines = self.proc.stdout.read().decode(errors="replace").strip().splitlines()
        try:
            stats = json.loads(lines[-1]) if lines else None
        except json.JSONDecodeError:
            return None
        return stats if isinstance(stats, dict) else None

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


def _reset(
    session: zenoh.Session,
    keys: Keys,
    doc: str,
    seq: int,
    refused: str = "the driver refused the scenario",
) -> ResetReply:
    replies = list(
        session.get(
            keys.reset, payload=ResetRequest(seq=seq, scene=doc).encode(), timeout=RESET_REPLY_S
        )
    )
    if not replies or replies[0].ok is None:
        raise SafetyStop("driver_lost", "the driver did not answer the reset request")
    try:
        reply = ResetReply.decode(replies[0].ok.payload.to_bytes())
    except ProtocolError as exc:
        raise RunError(f"malformed reset reply: {exc}") from None
    if not reply.ok:
        raise RunError(f"{refused}: {reply.message}")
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
    session: zenoh.Session,
    keys: Keys,
    controller: ArmController,
    doc: str,
    seq: int,
    refused: str = "the driver refused the scenario",
) -> tuple[ResetReply, dict[str, Any]]:
    """Reset the robot to a scenario with the controller silent, and leave the controller
    holding the gripper as the reset set it. Returns the reply and the scenario drawn
    (empty for a plain scene).

    Every command carries the gripper's state, and the driver follows it; a controller
    still streaming the last episode's gripper across the reset would open the gripper
    on an object the scenario puts in it (stack's red block), or close it on nothing.
    """
    with controller.silent():
        reply = _reset(session, keys, doc, seq, refused)
        meta = scenario_of(reply)
        controller.reset(gripper_closed=bool(meta.get("in_gripper")))
    return reply, meta


RECOVER_DOC = json.dumps({"recover": True})  # docs/protocol.md, the reset queryable


def recover_driver(
    session: zenoh.Session,
    keys: Keys,
    controller: ArmController,
    status: Latest[DriverStatus],
) -> str | None:
    """If the driver reports FAULT, ask it to recover (one reset ``{"recover": true}``,
    the controller silent); the error it recovered from, or None where it was in no
    fault. A refusal is a RunError."""
    st = status.wait(STATUS_WAIT_S)
    if st is None or st.mode is not DriverMode.FAULT:
        log.info("--recover: the driver is not in FAULT; nothing to recover")
        return None
    log.warning("the driver is in FAULT (%s): asking it to recover (--recover)", st.last_error)
    reset_robot(session, keys, controller, RECOVER_DOC, 1, "the driver did not recover")
    return st.last_error


def _in_fault(status: Latest[DriverStatus]) -> bool:
    st, _ = status.get()
    return st is not None and st.mode is DriverMode.FAULT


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
    summary.model_precision = policy.precision
    summary.model_calibration = policy.meta.calibration
    if task != policy.meta.task:
        log.warning("the model was trained on %r, running it on %r", policy.meta.task, task)
    requests = list(scenario_requests(settings, task))
    driver: DriverProcess | None = None
    robot = "franka" if settings.robot == "sim" else settings.robot
    keys = Keys(robot)
    starts = not settings.attach and (settings.robot == "sim" or settings.franka is not None)
    endpoint = settings.zenoh_endpoint or (free_endpoint() if starts else DEFAULT_ENDPOINT)
    if starts:
        driver = DriverProcess(robot, endpoint, settings.zenoh_config, settings.franka)
    telemetry: Telemetry | None = None
    cameras: dict[str, Camera] = {}
    controller: ArmController | None = None
    loop: PolicyLoop | None = None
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
        try:  # the driver's own limits, where it says them: the stricter of both
            info = query_robot_info(session, keys)
            limits = limits_for_robot(settings.controller.limits, info)
        except LimitsError as exc:
            raise RunError(f"robot {robot!r}: {exc}") from None
        if info is not None:
            log.info("robot %r is a %s: planning within the stricter limits", robot, info.model)
        controller_config = replace(settings.controller, limits=limits)
        for name, source in settings.cameras:
            cameras[name] = OpenCVCamera(name, source)
        for name in policy.meta.common["cameras"]:  # the model's cameras (model_dir.CAMERAS)
            cameras.setdefault(name, ZenohCamera(session, keys, name))
        static, ego = policy.meta.camera("static"), policy.meta.camera("ego")
        telemetry = Telemetry(
            settings.rerun,
            np.asarray(static.K),
            np.asarray(static.world_from_camera) if static.world_from_camera else None,
            ego_K=np.asarray(ego.K),
            ego_mount=None if ego.hand_from_camera is None else np.asarray(ego.hand_from_camera),
        )
        controller = ArmController(session, keys, states, controller_config)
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
        scene_poses = telemetry.follow_scene(session, keys, loop.t0)
        try:
            i, resets = 0, 0
            if settings.recover:
                summary.recovered_from = recover_driver(session, keys, controller, status)
                if summary.recovered_from is not None:
                    resets += 1
                    telemetry.put(
                        Event(
                            time.monotonic() - loop.t0,
                            f"driver recovered from FAULT: {summary.recovered_from}",
                            level="WARN",
                        )
                    )
            while i < len(requests):
                controller.stop_motion()
                resets += 1
                try:
                    reply, meta = reset_robot(session, keys, controller, requests[i], seq=resets)
                except RunError as exc:
                    if _in_fault(status) and not settings.recover:
                        raise RunError(f"{exc} (civil-run --recover asks it to)") from None
                    raise
                telemetry.put(EpisodeReset.of(time.monotonic() - loop.t0, reply.episode, meta))
                try:
                    time.sleep(0.05)
                    st, _ = status.get()
                    loop.wait_ready(
                        reply.episode,
                        after_driver_time=st.time
                        if st is not None and st.episode == reply.episode
                        else -1.0,
                    )
                    log.info("episode %d: running (the driver's episode %d)", i, reply.episode)
                    outcome = loop.run_episode(reply.episode)
                except SafetyStop as exc:
                    if exc.reason == "no_camera":
                        raise RunError(str(exc)) from None  # it cannot start
                    failed = exc.reason in settings.fail_episode_on
                    if not failed and (
                        exc.reason not in RETRIABLE or len(summary.retried) >= settings.retries
                    ):
                        raise
                    if not controller.stop_motion():
                        raise SafetyStop(
                            exc.reason, f"{exc}; the arm did not come to rest"
                        ) from None
                    if not failed:
                        summary.retried.append(
                            {"index": i, "reason": exc.reason, "detail": str(exc)}
                        )
                        log.warning(
                            "episode %d stopped (%s), arm at rest; running it again", i, exc
                        )
                        telemetry.put(
                            Event(
                                time.monotonic() - loop.t0,
                                f"safety stop: {exc}; episode run again",
                                level="WARN",
                            )
                        )
                        continue
                    # The policy drove the arm there: a failed episode; the run goes on.
                    log.warning("episode %d failed (%s), arm at rest", i, exc)
                    telemetry.put(
                        Event(time.monotonic() - loop.t0, f"episode failed: {exc}", level="WARN")
                    )
                    outcome, ended_by = EpisodeOutcome(False, 0, 0.0), exc.reason
                else:
                    ended_by = None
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
                        "ended_by": ended_by,  # the safety stop that failed it, if one did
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
        if scene_poses is not None:
            scene_poses.close()
            summary.scene_poses_dropped = scene_poses.counter.dropped
        token_sub.undeclare()
    finally:
        if controller is not None:
            controller.close()
            summary.commands_sent = controller.stats.commands
            summary.command_gaps = controller.stats.command_gaps
            summary.command_gap_ms_max = controller.stats.max_command_gap_s * 1e3
            summary.command_put_errors = controller.stats.put_errors
            summary.controller_realtime = controller.stats.realtime
        if loop is not None:
            loop.close()
        for cam in cameras.values():
            cam.close()
        if telemetry is not None:
            telemetry.close()
            summary.telemetry_dropped = telemetry.dropped
            summary.telemetry_delivered = telemetry.delivered
        if session is not None:
            session.close()
        if driver is not None:
            stats = driver.stop()
            summary.driver = None if stats is None else {k: stats.get(k) for k in _DRIVER_COUNTS}
    return summary
