"""The PyBullet Franka Panda driver: physics in real time, spoken to over Zenoh.

Threads and processes, and who owns what:
- the physics loop (the caller of :meth:`SimDriver.run`) owns the PyBullet client: it
  steps at 240 Hz, applies commands, runs the watchdog, serves resets and publishes the
  joint states, the status and the scene's object poses;
- Zenoh's threads decode commands and reset queries and hand them to the physics loop;
- a camera thread asks the physics loop for a pose snapshot at the camera rate, has the
  render process (``renderer.py``) draw it, and publishes the frames.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
import zenoh

from civil.runtime.endpoint import DriverEndpoint, Pacer, stats_summary
from civil.runtime.limits import FRANKA, N_JOINTS, JointLimits, robot_info_from_limits
from civil.runtime.protocol import (
    MAX_SCENE_STATE_OBJECTS,
    CameraFrame,
    DriverMode,
    Encoding,
    Keys,
    ObjectPose,
    ProtocolError,
    ResetReply,
    ResetRequest,
    SceneState,
    object_name_problem,
    parse_document,
)
from civil.runtime.smoothing import VelocityTracker
from civil.runtime.transport import ZenohSettings
from civil.sim_robot.renderer import CAMERAS, RenderProcess
from civil.sim_robot.scene import Scene, SceneError, default_scene
from civil.sim_robot.tasks import (
    Scenario,
    ScenarioError,
    SuccessDetector,
    place_scenario,
    sample_scenario,
)
from civil.sim_robot.world import (
    FINGER_JOINTS,
    HOME_Q,
    PHYSICS_HZ,
    World,
)

log = logging.getLogger(__name__)

_CAMERA_JOIN_S = 0.1  # s: two frames render in about 50 ms
REST_VELOCITY = 1e-3  # rad/s: below this on every joint the arm counts as at rest


@dataclass(frozen=True)
class DriverConfig:
    robot: str = "franka"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    physics_hz: float = PHYSICS_HZ
    state_hz: float = 120.0
    status_hz: float = 10.0
    scene_hz: float = 24.0  # object poses (SCENE_STATE): every 10th physics tick at 240 Hz
    camera_hz: float = 10.0
    cameras: bool = True
    gui: bool = False
    limits: JointLimits = FRANKA

    def __post_init__(self) -> None:
        Keys(self.robot)  # validates the name
        for name in ("physics_hz", "state_hz", "status_hz", "scene_hz", "camera_hz"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"DriverConfig.{name} must be a positive number, got {value!r}")
        for name in ("state_hz", "scene_hz"):
            if getattr(self, name) > self.physics_hz:
                raise ValueError(
                    f"DriverConfig.{name} ({getattr(self, name)}) cannot exceed "
                    f"physics_hz ({self.physics_hz})"
                )


@dataclass
class DriverStats:
    ticks: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    overruns: int = 0  # physics ticks that started late by more than one period
    states_published: int = 0
    scenes_published: int = 0  # SCENE_STATE messages
    frames_published: int = 0
    commands_received: int = 0
    commands_malformed: int = 0  # dropped as not decodable
    commands_missed: int = 0  # civil.runtime.endpoint.EndpointStats says what these count
    # (the runtime commands at 250 Hz, physics ticks at physics_hz)
    commands_superseded: int = 0
    resets: int = 0
    tick_lateness_s: list[float] = field(default_factory=list, repr=False)
    command_latency_s: list[float] = field(default_factory=list, repr=False)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else 0.0

    def summary(self) -> dict[str, float | int]:
        """Counters, the real-time factor, and tails of tick lateness and command latency
        (``civil.runtime.endpoint.stats_summary``)."""
        return {**stats_summary(self), "real_time_factor": self.real_time_factor}


@dataclass
class _Reset:
    scene: Scene
    scenario: Scenario | None = None
    done: threading.Event = field(default_factory=threading.Event)
    episode: int = 0


@dataclass
class _Snapshot:
    done: threading.Event = field(default_factory=threading.Event)
    time: float = 0.0
    poses: np.ndarray | None = None
    scene: Scene | None = None
    scene_version: int = 0


class SimDriver:
    """A simulated Franka behind the wire protocol. Create, then :meth:`run` until ``stop``."""

    def __init__(
        self,
        config: DriverConfig,
        scene: Scene | None = None,
    ) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        self.stats = DriverStats()
        self._detector: SuccessDetector | None = None
        self._stop = threading.Event()
        self._requests: queue.SimpleQueue[_Reset | _Snapshot] = queue.SimpleQueue()
        self._dt = 1.0 / config.physics_hz
        self._client = pb.connect(pb.GUI if config.gui else pb.DIRECT)
        self.world = World.create(self._client, scene or default_scene())
        pb.setTimeStep(self._dt, physicsClientId=self._client)
        for j in FINGER_JOINTS:
            pb.changeDynamics(
                self.world.robot, j, lateralFriction=1.5, physicsClientId=self._client
            )
        self._tracker = VelocityTracker(self._dt, config.limits)
        self._mode = DriverMode.IDLE
        self._tripped = False
        self._last_error = ""
        self._episode = 0
        self._scene_version = 0
        self._gripper_closed = False
        self._scene_seq = 0
        self._scene_bodies: list[tuple[str, int]] = []  # what SCENE_STATE carries
        self._scene_bodies_version = -1

        self._endpoint = DriverEndpoint(
            config.zenoh,
            self.keys,
            robot_info_from_limits("panda", config.limits),
            self.stats,
            self._on_reset,
            lambda: self._episode,
        )
        session = self._endpoint.session
        self._scene_pub = session.declare_publisher(
            self.keys.scene, congestion_control=zenoh.CongestionControl.DROP
        )
        self._frame_pubs = {
            cam.name: session.declare_publisher(
                self.keys.camera(cam.name), congestion_control=zenoh.CongestionControl.DROP
            )
            for cam in CAMERAS
        }
        self._render: RenderProcess | None = None
        self._camera_thread: threading.Thread | None = None
        if config.cameras:
            self._render = RenderProcess(self.world.scene)
            self._camera_thread = threading.Thread(
                target=self._camera_loop, name="civil-cameras", daemon=True
            )

    # ------------------------------------------------------------ public

    def stop(self) -> None:
        """Ask :meth:`run` to return; safe from signal handlers and other threads."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> DriverStats:
        """Step physics in real time until :meth:`stop` (or ``duration_s`` of wall time)."""
        if self._camera_thread is not None:
            self._camera_thread.start()
        start = time.perf_counter()
        pacer = Pacer(self._dt, self.stats)
        next_state = next_status = next_scene = 0.0
        try:
            while not self._stop.is_set():
                now = time.perf_counter()
                if duration_s is not None and now - start >= duration_s:
                    break
                self._serve_requests()
                self._step()
                sim_t = self.stats.sim_time_s
                if sim_t >= next_state:
                    self._publish_state()
                    next_state += 1.0 / self.config.state_hz
                if sim_t >= next_status:
                    self._publish_status()
                    next_status += 1.0 / self.config.status_hz
                if sim_t >= next_scene:
                    self._publish_scene()
                    next_scene += 1.0 / self.config.scene_hz
                pacer.wait()
        finally:
            self.stats.wall_time_s = time.perf_counter() - start
            self._stop.set()
        return self.stats

    def close(self) -> None:
        self._stop.set()
        if self._camera_thread is not None and self._camera_thread.is_alive():
            # Once stopped, the camera thread ends after the frame it is rendering; but while the
            # render process is still starting (a signal right after start-up) it waits on it for
            # as long as that takes. Ending the process closes its pipe and so ends that wait.
            self._camera_thread.join(timeout=_CAMERA_JOIN_S)
            if self._camera_thread.is_alive() and self._render is not None:
                self._render.terminate()
                self._camera_thread.join(timeout=_CAMERA_JOIN_S)
        if self._render is not None:
            self._render.close()
        self._endpoint.close()
        pb.disconnect(self._client)

    # ------------------------------------------------------------ physics thread

    def _step(self) -> None:
        q, _, _ = self.world.joint_state()
        target = self._command_target()
        v = self._tracker.step(target, q).velocity
        if self._mode is DriverMode.STOPPING and np.all(np.abs(v) < REST_VELOCITY):
            self._set_mode(DriverMode.STOPPED)
        self.world.command(v, self._gripper_closed)
        self.world.step()
        self.stats.ticks += 1
        self.stats.sim_time_s += self._dt

    def _command_target(self) -> np.ndarray:
        """The joint-velocity target for this tick: the fresh command's, or zero."""
        cmd, left = self._endpoint.command(time.monotonic())
        if cmd is None:
            return np.zeros(N_JOINTS)
        if left < 0:
            if self._mode is DriverMode.RUNNING:
                log.info(
                    "command watchdog: no command for %.0f ms, stopping", cmd.effective_ttl * 1e3
                )
                self._tripped = True
                self._set_mode(DriverMode.STOPPING)
            return np.zeros(N_JOINTS)
        if self._mode is not DriverMode.RUNNING:
            self._tripped = False
            self._set_mode(DriverMode.RUNNING)
        self._gripper_closed = cmd.gripper > 0.5
        return np.clip(cmd.dq, -self.config.limits.dq_max, self.config.limits.dq_max)

    def _set_mode(self, mode: DriverMode) -> None:
        if mode is not self._mode:
            self._mode = mode
            self._publish_status()

    def _serve_requests(self) -> None:
        while True:
            try:
                req = self._requests.get_nowait()
            except queue.Empty:
                return
            if isinstance(req, _Reset):
                self._do_reset(req)
            else:
                req.time = self.stats.sim_time_s
                req.poses = self.world.poses()
                req.scene = self.world.scene
                req.scene_version = self._scene_version
                req.done.set()

    def _do_reset(self, req: _Reset) -> None:
        if req.scenario is not None:
            place_scenario(self.world, req.scenario)
            self._detector = SuccessDetector(req.scenario)
        else:
            self.world.load_scene(req.scene)
            self.world.reset_arm(HOME_Q, gripper_open=True)
            self._detector = None
        gripper_closed = req.scenario is not None and bool(req.scenario.in_gripper)
        self.world.command(np.zeros(N_JOINTS), gripper_closed=gripper_closed)
        self._tracker.reset(np.zeros(N_JOINTS))
        self._endpoint.forget_commands()
        self._gripper_closed = gripper_closed
        self._tripped = False
        self._episode += 1
        self._scene_version += 1
        self.stats.resets += 1
        self._mode = DriverMode.IDLE
        req.episode = self._episode
        req.done.set()
        self._publish_status()

    def _publish_state(self) -> None:
        q, dq, width = self.world.joint_state()
        self._endpoint.publish_state(self.stats.sim_time_s, q, dq, width)

    def _publish_scene(self) -> None:
        """The scene's object poses, in the base frame (the base stands at the world's
        origin, unrotated). Objects whose names SCENE_STATE cannot carry are left out."""
        if self._scene_bodies_version != self._scene_version:
            self._scene_bodies = []
            for name, body in self.world.objects.items():
                problem = object_name_problem(name)
                if len(self._scene_bodies) >= MAX_SCENE_STATE_OBJECTS:
                    problem = f"more than {MAX_SCENE_STATE_OBJECTS} objects"
                if problem:
                    log.warning("object %.80r is left out of the scene's poses: %s", name, problem)
                else:
                    self._scene_bodies.append((name, body))
            self._scene_bodies_version = self._scene_version
        poses = []
        for name, body in self._scene_bodies:
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self._client)
            try:
                poses.append(ObjectPose(name, pos, orn))
            except ValueError as exc:  # a body the physics lost (NaN): shown no more
                log.debug("scene pose left out: %s", exc)
        self._scene_seq += 1
        msg = SceneState(
            seq=self._scene_seq, time=self.stats.sim_time_s, episode=self._episode, objects=poses
        )
        self._scene_pub.put(msg.encode())
        self.stats.scenes_published += 1

    def _publish_status(self) -> None:
        success = self._detector.update(self.world) if self._detector is not None else False
        self._endpoint.publish_status(
            self.stats.sim_time_s,
            self._mode,
            self._tripped,
            self._episode,
            self._last_error,
            success=success,
        )

    # ------------------------------------------------------------ Zenoh threads

    def _on_reset(self, request: ResetRequest) -> ResetReply:
        seq = request.seq
        try:
            scene, scenario = parse_reset(request.scene)
        except Exception as exc:  # every bad request gets its error reply
            if not isinstance(exc, ProtocolError | SceneError | ScenarioError):
                log.warning("reset request refused: %s: %s", type(exc).__name__, exc)
                exc = SceneError(f"bad reset document ({type(exc).__name__}: {exc})")
            return ResetReply(seq=seq, ok=False, episode=self._episode, message=str(exc))
        job = _Reset(scene, scenario)
        self._requests.put(job)
        if not job.done.wait(timeout=5.0):
            reply = ResetReply(
                seq=seq, ok=False, episode=self._episode, message="driver did not reset in 5 s"
            )
        else:
            # A scenario's reply carries it, so the caller learns what was drawn (seen region, seed).
            message = scenario.to_json() if scenario is not None else f"loaded {scene.name!r}"
            reply = ResetReply(seq=seq, ok=True, episode=job.episode, message=message)
        return reply

    # ------------------------------------------------------------ camera thread

    def _camera_loop(self) -> None:
        assert self._render is not None
        period = 1.0 / self.config.camera_hz
        rendered_version = 0
        seq = 0
        next_frame = time.monotonic()
        while not self._stop.is_set():
            snap = _Snapshot()
            self._requests.put(snap)
            while not snap.done.wait(timeout=0.02):
                if self._stop.is_set():
                    return
            assert snap.poses is not None and snap.scene is not None
            if snap.scene_version != rendered_version:
                self._render.set_scene(snap.scene)
                rendered_version = snap.scene_version
            try:
                frames = self._render.render(snap.poses)
            except (EOFError, OSError) as exc:
                if not self._stop.is_set():
                    self._last_error = f"render process died: {exc}"
                    log.error(self._last_error)
                return
            seq += 1
            for cam, image in zip(CAMERAS, frames.images, strict=True):
                frame = CameraFrame(
                    seq=seq,
                    capture_time=snap.time,
                    camera=cam.name,
                    encoding=Encoding.RGB8,
                    pixels=image,
                )
                self._frame_pubs[cam.name].put(frame.encode())
            self.stats.frames_published += 1
            next_frame += period
            delay = next_frame - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -period:  # far behind: start the schedule again from now
                next_frame = time.monotonic()
            # else a little late: the next frame comes at once, keeping the rate on average


MAX_SCENE_OBJECTS = 64  # objects in one reset document's scene
MAX_SEED = 2**32 - 1


def parse_reset(text: str) -> tuple[Scene, Scenario | None]:
    """A reset request's document: empty (the default scene), a scene, a task scenario, or
    ``{"sample": {"task", "split", "seed"}}`` for the driver to draw a scenario itself.

    Anything else raises :class:`ProtocolError`, :class:`SceneError` or
    :class:`ScenarioError`, in time linear in the document's size: it is bounded
    (:func:`parse_document`: size and depth; at most :data:`MAX_SCENE_OBJECTS` objects)
    before any of it is interpreted.
    """
    if not text:
        return default_scene(), None
    doc = parse_document(text, "reset document")
    if not isinstance(doc, dict):
        raise SceneError("a reset document must be a JSON object")
    scene = doc.get("scene") if "task" in doc else doc
    objects = scene.get("objects") if isinstance(scene, dict) else None
    if isinstance(objects, list) and len(objects) > MAX_SCENE_OBJECTS:
        raise SceneError(f"a scene holds at most {MAX_SCENE_OBJECTS} objects, got {len(objects)}")
    if set(doc) == {"sample"}:
        spec = doc["sample"]
        if (
            not isinstance(spec, dict)
            or set(spec) != {"task", "split", "seed"}
            or not isinstance(spec["task"], str)
            or not isinstance(spec["split"], str)
            or not isinstance(spec["seed"], int)
            or isinstance(spec["seed"], bool)
            or not 0 <= spec["seed"] <= MAX_SEED
        ):
            raise ScenarioError(
                'a sample request is {"sample": {"task": T, "split": S, "seed": N}}, '
                f"with 0 <= N <= {MAX_SEED}"
            )
        scenario = sample_scenario(spec["task"], spec["split"], spec["seed"])
        return scenario.scene, scenario
    if "task" in doc:
        scenario = Scenario.from_dict(doc)
        return scenario.scene, scenario
    return Scene.from_dict(doc), None
