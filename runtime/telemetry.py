"""Live traces to Rerun, never in the way of control.

The control loop hands small records to :class:`Telemetry` (``put`` never blocks); a
thread of its own turns them into Rerun calls. When the queue is full, records are dropped
and counted: a stalled viewer or a slow network costs telemetry, not control.

Modes: ``spawn`` opens a viewer on this computer (refused without the viewer on PATH or
without a display), ``serve`` starts a gRPC server on 127.0.0.1:9876 (another address
only when asked for: ``--rerun-bind``; from a laptop, tunnel it:
``ssh -L 9876:localhost:9876 ROBOT``, then ``rerun rerun+http://localhost:9876/proxy``),
``save:PATH`` writes a .rrd file, ``off`` does nothing.

Camera images go out JPEG-compressed unless ``raw_images`` (``--rerun-raw-images``) is set,
and rows are batched into chunks of up to a second (:data:`BATCH_FLUSH_S`). Every wait on the SDK is bounded: a viewer
that is gone costs the recording, never the run's end (:meth:`Telemetry.close`).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import queue
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from civil.runtime.protocol import Keys, SceneState
from civil.runtime.transport import Latest

log = logging.getLogger(__name__)

TIMELINE = "time"  # seconds since the run started
TICK = "tick"  # policy tick number, counted over the whole run
EPISODE_TICK = "episode_tick"  # policy tick number within the episode, 0 at its reset
EPISODE = "episode"  # the driver's episode number, set by each episode's events
# The robot's base frame in the URDF. The model's "world" (where its fixed cameras stand,
# world_from_camera) is the robot's base frame: the simulator stands the base at the origin.
BASE_FRAME = "panda_link0"
STATIC_CAMERA_FRAME = "static_camera"
STATIC_IMAGE_FRAME = "static_camera/image"
# The hand camera hangs from the hand link at the mount the model's metadata gives
# (``hand_from_camera``, recorded with the demonstrations). A model exported before the
# field has none: it was trained in civil-sim, whose mount this is (sim_robot/world.py,
# hand_from_ego_camera; tests/runtime/test_telemetry.py checks the two agree), in the hand
# frame, camera axes OpenCV's (x right, y down, z forward).
HAND_FRAME = "panda_hand"
HAND_CAMERA_FRAME = "hand_camera"
HAND_IMAGE_FRAME = "hand_camera/image"
HAND_FROM_EGO_CAMERA = np.array(
    [[0.0, -1.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.03], [0.0, 0.0, 0.0, 1.0]]
)
FINGER_LIMIT_M = (
    0.04  # panda_finger_joint1/2's upper limit in panda.urdf; each finger is half the width
)
QUEUE_SIZE = 256
# Rows are batched into a chunk per entity for this long or this many bytes (Rerun's default,
# 200 ms, made some 640 chunks of one short episode): a live viewer lags by up to this much.
BATCH_FLUSH_S = 1.0
BATCH_FLUSH_BYTES = 8 << 20
VIEWER_START_S = 10.0  # how long --rerun spawn waits for the viewer to listen
# A scene object's pose is logged again only once it moved by more than this (m, and
# quaternion components): logging one costs some 0.3 ms of the telemetry thread, and most
# objects stand still while one is carried.
SCENE_MOVE_M = 1e-3
SCENE_TURN = 1e-3
FRANKA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")


class TelemetryError(ValueError):
    """A --rerun value that cannot be used."""


@dataclass(frozen=True)
class TelemetrySettings:
    mode: str = "off"  # spawn | serve | save | off
    path: Path | None = None  # for save
    grpc_port: int = 9876
    # Where ``serve`` listens: this computer only, unless the user names another address
    # (``--rerun-bind 0.0.0.0``): the stream carries the robot's state and camera images,
    # and Rerun's server has no authentication.
    bind: str = "127.0.0.1"
    raw_images: bool = False  # keep camera images raw (some 15x the bytes) instead of JPEG
    jpeg_quality: int = 85

    def __post_init__(self) -> None:
        if not 1 <= self.jpeg_quality <= 100:
            raise TelemetryError(f"jpeg_quality must be from 1 to 100, got {self.jpeg_quality}")

    def check(self) -> None:
        """Refuse, before anything starts, what cannot work here: ``spawn`` without the
        viewer on PATH or without a display (the viewer would never connect, and the
        recording would wait for it)."""
        if self.mode != "spawn":
            return
        if shutil.which("rerun") is None:
            raise TelemetryError(
                "--rerun spawn needs the Rerun viewer `rerun` on PATH "
                "(or use --rerun serve or --rerun save:PATH)"
            )
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            raise TelemetryError(
                "--rerun spawn needs a display (DISPLAY and WAYLAND_DISPLAY are unset); "
                "use --rerun serve or --rerun save:PATH"
            )

    @classmethod
    def parse(cls, text: str) -> TelemetrySettings:
        if text in ("spawn", "serve", "off"):
            return cls(mode=text)
        if text.startswith("save:") and len(text) > 5:
            return cls(mode="save", path=Path(text[5:]))
        raise TelemetryError(f"--rerun must be spawn, serve, save:PATH or off, got {text!r}")


@dataclass
class Tick:
    """What one policy tick shows."""

    time: float  # s since start
    tick: int
    q: np.ndarray  # (7,) rad
    gripper_width: float  # m
    target: np.ndarray  # (7,) rad/s, the policy's
    commanded: np.ndarray  # (7,) rad/s, the smoothed stream's latest
    gripper_command: float
    markers_cam: np.ndarray  # (n, 3) predicted marker positions in the static camera frame, m
    markers_label: str = "predicted"  # what they are: "detected" while recording a real scene
    latency_ms: dict[str, float] = field(default_factory=dict)
    deadline_missed: bool = False
    static_image: np.ndarray | None = None  # only when a new frame arrived
    ego_image: np.ndarray | None = None
    episode_tick: int = -1  # tick within the episode (from 1); -1: not known


@dataclass(frozen=True)
class SceneObject:
    """One object of a scenario's scene, as the reset reply states it (m, rad, world frame =
    the robot's base frame)."""

    name: str
    shape: str  # box | sphere | cylinder
    size: tuple[
        float, float, float
    ]  # box: edges; sphere: (diameter, -, -); cylinder: (diameter, -, height)
    position: tuple[float, float, float]
    yaw: float = 0.0
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)


@dataclass
class EpisodeReset:
    """What the robot was reset to: the scene's objects at their initial poses, and the
    marked objects' names (their true markers sit at the objects' origins)."""

    time: float
    episode: int
    objects: list[SceneObject] = field(default_factory=list)
    marked: tuple[str, ...] = ()

    @classmethod
    def of(cls, time: float, episode: int, scenario: dict[str, Any]) -> EpisodeReset:
        """From a reset reply's scenario (``civil.runtime.app.scenario_of``; {} for a
        driver that sends none): its objects and the names it marks."""
        marked = scenario.get("marked")
        names = tuple(m for m in marked if isinstance(m, str)) if isinstance(marked, list) else ()
        return cls(time, episode, scene_objects(scenario), names)


@dataclass
class ScenePoses:
    """Where a simulator says its scene's objects are now (SCENE_STATE): they move the
    objects of the last :class:`EpisodeReset` and their true markers. Display only."""

    time: float  # s since start, at receipt
    state: SceneState


@dataclass
class Event:
    time: float
    text: str
    level: str = "INFO"
    episode: int = -1
    success: bool | None = None


def _numbers(value: Any, n: int) -> tuple[float, ...] | None:
    if not (isinstance(value, list) and len(value) == n):
        return None
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
        return None
    out = tuple(float(v) for v in value)
    return out if all(np.isfinite(out)) else None


def scene_objects(scenario: dict[str, Any]) -> list[SceneObject]:
    """The objects of a reset reply's scenario (``{"scene": {"objects": [...]}}``, see
    sim_robot/scene.py), skipping any the runtime cannot draw; none for another driver's
    reply. Only for display: the runtime never acts on these."""
    scene = scenario.get("scene")
    items = scene.get("objects") if isinstance(scene, dict) else None
    out = []
    for o in items if isinstance(items, list) else []:
        if not isinstance(o, dict) or not isinstance(o.get("name"), str):
            continue
        size, pos = _numbers(o.get("size"), 3), _numbers(o.get("position"), 3)
        rgba = _numbers(o.get("rgba"), 4) or (0.5, 0.5, 0.5, 1.0)
        yaw = o.get("yaw", 0.0)
        if (
            o.get("shape") not in ("box", "sphere", "cylinder")
            or size is None
            or pos is None
            or not (isinstance(yaw, int | float) and np.isfinite(yaw))
        ):
            continue
        out.append(SceneObject(o["name"], o["shape"], size, pos, float(yaw), rgba))
    return out


def finger_position(gripper_width: float) -> float:
    """Each finger joint's position (m) for a gripper width, inside the URDF's limits: a
    measured width a hair outside them would otherwise warn on every tick."""
    return min(max(gripper_width / 2, 0.0), FINGER_LIMIT_M)


def franka_urdf() -> Path | None:
    """The Panda's URDF and meshes from the pybullet_data package, found without importing
    pybullet (the runtime never does)."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        return None
    path = Path(next(iter(spec.submodule_search_locations))) / "franka_panda" / "panda.urdf"
    return path if path.is_file() else None


def load_urdf_tree(rr: Any, urdf: Path, entity_path_prefix: str) -> Any:
    """The URDF as Rerun's ``UrdfTree``, its meshes resolved. pybullet_data's panda.urdf
    names them ``package://meshes/...`` relative to its own folder, which Rerun cannot
    resolve: the tree is read from a copy whose mesh paths are absolute."""
    text = urdf.read_text().replace("package://", f"{urdf.parent.resolve()}/")
    with tempfile.TemporaryDirectory(prefix="civil-urdf-") as tmp:
        copy = Path(tmp) / urdf.name
        copy.write_text(text)
        return rr.urdf.UrdfTree.from_file_path(copy, entity_path_prefix=entity_path_prefix)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def spawn_viewer(port: int, timeout: float = VIEWER_START_S) -> None:
    """Start the Rerun viewer (``rerun`` on PATH) listening on ``port``, unless one already
    listens there, and wait until it does. The SDK's own spawn waits without end for a
    viewer that starts but never listens (no usable display): this one gives up after
    ``timeout`` s, stops the viewer it started, and says so in one line."""
    if _listening(port):
        return
    viewer = shutil.which("rerun")
    if viewer is None:
        raise TelemetryError("--rerun spawn needs the Rerun viewer `rerun` on PATH")
    proc = subprocess.Popen(
        [viewer, "--port", str(port), "--memory-limit", "75%", "--expect-data-soon"],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the viewer outlives the run, and Ctrl-C in it
        env={**os.environ, "RERUN_APP_ONLY": "true"},
    )
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if _listening(port):
            return
        if proc.poll() is not None:
            raise TelemetryError(
                f"--rerun spawn: the Rerun viewer exited ({proc.returncode}) before it listened; "
                "use --rerun serve or --rerun save:PATH"
            )
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    raise TelemetryError(
        f"--rerun spawn: the Rerun viewer did not listen on port {port} within {timeout:.0f} s "
        "(no usable display?); use --rerun serve or --rerun save:PATH"
    )


def _entity_name(name: str) -> str:
    """An object's name as one entity path part ("red block" -> "red_block")."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "object"


class Telemetry:
    """``static_K``/``static_pose``: the static camera's intrinsics (px) and its pose in the
    robot's base frame; ``ego_K``: the hand camera's intrinsics, ``ego_mount`` its pose in
    the hand's frame (None: :data:`HAND_FROM_EGO_CAMERA`, the simulator's). Each K None
    leaves that camera out of the 3D view."""

    def __init__(
        self,
        settings: TelemetrySettings,
        static_K: np.ndarray | None,
        static_pose: np.ndarray | None,
        application: str = "civil",
        ego_K: np.ndarray | None = None,
        ego_mount: np.ndarray | None = None,
    ) -> None:
        self.settings = settings
        self._ego_mount = HAND_FROM_EGO_CAMERA if ego_mount is None else np.asarray(ego_mount)
        self.dropped = 0
        self.sent = 0
        # The telemetry thread's CPU time (s) spent on ticks, and their number: what one
        # tick costs beside the control loop (the SDK's own threads not counted).
        self.tick_cpu_s = 0.0
        self.ticks_logged = 0
        # False when close() could not hand everything to the sink in time (no viewer).
        self.delivered = True
        # Scene poses that were not drawn: of another episode than the last reset's, or of
        # an object that reset did not name.
        self.scene_poses_ignored = 0
        self._queue: queue.Queue[Tick | Event | EpisodeReset | ScenePoses | None] = queue.Queue(
            maxsize=QUEUE_SIZE
        )
        self._thread: threading.Thread | None = None
        self._rr: Any = None
        if settings.mode == "off":
            return
        import rerun as rr  # noqa: PLC0415

        self._rr = rr
        self._rec = rr.RecordingStream(
            application,
            batcher_config=rr.ChunkBatcherConfig(
                flush_tick=BATCH_FLUSH_S, flush_num_bytes=BATCH_FLUSH_BYTES
            ),
        )
        if settings.mode == "spawn":
            settings.check()
            spawn_viewer(settings.grpc_port)
            self._rec.connect_grpc(f"rerun+http://127.0.0.1:{settings.grpc_port}/proxy")
        elif settings.mode == "serve":
            # RelayServerSink from Rerun 0.47 on; GrpcServerSink before (an alias since).
            server = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
            sink = server(bind_ip=settings.bind, port=settings.grpc_port)
            self._rec.set_sinks(sink)
            url = sink.uri() if callable(sink.uri) else sink.uri
            log.warning("Rerun: connect a viewer with `rerun %s`", url)
        else:
            assert settings.path is not None
            settings.path.parent.mkdir(parents=True, exist_ok=True)
            self._rec.save(str(settings.path))
        self._send_blueprint()
        self._log_static(static_K, static_pose)
        if ego_K is not None:
            self._log_hand_camera(np.asarray(ego_K))
        self._thread = threading.Thread(target=self._run, name="civil-telemetry", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ control side (never blocks)

    @property
    def enabled(self) -> bool:
        """Whether anything is recorded (``--rerun`` other than ``off``)."""
        return self._rr is not None

    def follow_scene(self, session: Any, keys: Keys, t0: float) -> Latest[SceneState] | None:
        """Subscribe to the driver's SCENE_STATE and show each as :class:`ScenePoses` at its
        time since ``t0`` (monotonic s): the simulator's object poses, for the 3D view
        only. None where nothing is recorded; the caller closes what it returns."""
        if not self.enabled:
            return None

        def show(state: SceneState) -> None:
            self.put(ScenePoses(time.monotonic() - t0, state))

        return Latest(session, keys.scene, SceneState.decode, on_message=show)

    def put(self, item: Tick | Event | EpisodeReset | ScenePoses) -> None:
        if self._rr is None:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 1.0) -> None:
        """Log what is queued and hand it to the sink, waiting at most about ``timeout`` s
        for each of the thread and the sink. A sink that cannot take it (a viewer that never
        connected or went away) is left as it is: ``delivered`` turns False, and the SDK's
        own wait at exit is the caller's to skip (cli.run_command)."""
        if self._thread is None:
            return
        while True:  # the queue may be full: what does not fit in the time is dropped
            try:
                self._queue.put_nowait(None)
                break
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._queue.get_nowait()
                    self.dropped += 1
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.delivered = False
            log.warning("Rerun: the telemetry thread did not finish in %.1f s", timeout)
            return
        try:
            self._rec.flush(timeout_sec=timeout)
        except Exception as exc:  # the SDK raises when the timeout passes
            self.delivered = False
            log.warning(
                "Rerun: the recording could not be handed over in %.1f s (%s)", timeout, exc
            )
            return
        if self.settings.mode == "save":
            self._rec.disconnect()  # a file: closes at once

    # ------------------------------------------------------------ telemetry thread

    def _send_blueprint(self) -> None:
        import rerun.blueprint as rrb  # noqa: PLC0415

        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="static camera", origin="world/static_camera/image"),
                    rrb.Spatial2DView(name="hand camera", origin="world/hand_camera/image"),
                ),
                rrb.Vertical(
                    rrb.Spatial3DView(name="robot", origin="world"),
                    rrb.TextLogView(name="events", origin="events"),
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="joint positions (rad)", origin="robot/q"),
                    rrb.TimeSeriesView(
                        name="velocity: policy target vs smoothed (rad/s)", origin="robot/dq"
                    ),
                    rrb.TimeSeriesView(name="gripper", origin="robot/gripper"),
                    rrb.TimeSeriesView(name="latency (ms)", origin="latency"),
                ),
                column_shares=[2, 2, 2],
            ),
            collapse_panels=True,
        )
        self._rec.send_blueprint(bp)

    def _log_static(self, static_K: np.ndarray | None, static_pose: np.ndarray | None) -> None:
        rr = self._rr
        rec = self._rec
        self._tree: Any = None  # the Franka's URDF tree, where it could be logged
        self._joint_names: list[str] = []  # its joints that the ticks move
        self._joint_names_arrow: Any = None  # the same, as the tree's batch call takes them
        self._sequences: dict[str, int] = {}  # the sequence timelines' current values
        self._scene_paths: list[str] = []  # entities the last EpisodeReset logged
        self._scene_episode = -1  # the last EpisodeReset's episode
        self._scene_frames: dict[str, tuple[str, str]] = {}  # object -> (entity, frame)
        self._scene_logged: dict[str, np.ndarray] = {}  # object -> last logged xyz + xyzw
        # One transform tree for the 3D view: its origin ("world") is the robot's base
        # frame, and the camera and the markers hang from it by named frames.
        rec.log("world", rr.CoordinateFrame(BASE_FRAME), static=True)
        urdf = franka_urdf()
        if urdf is not None:
            try:
                tree = load_urdf_tree(rr, urdf, "world/robot")
                tree.log_to_recording(rec)  # meshes as static assets, once
                present = {j.name for j in tree.joints()}
                self._joint_names = [n for n in FRANKA_JOINTS + FINGER_JOINTS if n in present]
                import pyarrow as pa  # noqa: PLC0415 (Rerun's own dependency)

                self._joint_names_arrow = pa.array([self._joint_names], pa.list_(pa.utf8()))
                self._tree = tree
            except Exception as exc:
                log.warning("Rerun: the Franka model could not be logged (%s)", exc)
        if static_K is not None and static_pose is not None:
            rec.log(
                "world/static_camera",
                rr.Transform3D(
                    translation=static_pose[:3, 3],
                    mat3x3=static_pose[:3, :3],
                    parent_frame=BASE_FRAME,
                    child_frame=STATIC_CAMERA_FRAME,
                ),
                static=True,
            )
            h, w = round(static_K[1, 2] * 2), round(static_K[0, 2] * 2)
            rec.log(
                "world/static_camera/image",
                rr.Pinhole(
                    image_from_camera=static_K,
                    width=w,
                    height=h,
                    camera_xyz=rr.ViewCoordinates.RDF,
                    parent_frame=STATIC_CAMERA_FRAME,
                    child_frame=STATIC_IMAGE_FRAME,
                ),
                rr.CoordinateFrame(STATIC_IMAGE_FRAME),  # the image lies in the image plane
                static=True,
            )
            # The predicted markers are points in the camera's frame (m).
            rec.log(
                "world/static_camera/markers",
                rr.CoordinateFrame(STATIC_CAMERA_FRAME),
                static=True,
            )
        # Each plot's seven joints are one entity, one series per joint, so that a tick
        # logs each with one call.
        joints = [f"j{i + 1}" for i in range(7)]
        rec.log("robot/q", rr.SeriesLines(names=joints), static=True)
        for kind in ("target", "smoothed"):
            names = [f"{kind} {j}" for j in joints]
            rec.log(f"robot/dq/{kind}", rr.SeriesLines(names=names), static=True)

    def _log_hand_camera(self, K: np.ndarray) -> None:
        rr, rec = self._rr, self._rec
        rec.log(
            "world/hand_camera",
            rr.Transform3D(
                translation=self._ego_mount[:3, 3],
                mat3x3=self._ego_mount[:3, :3],
                parent_frame=HAND_FRAME,
                child_frame=HAND_CAMERA_FRAME,
            ),
            static=True,
        )
        rec.log(
            "world/hand_camera/image",
            rr.Pinhole(
                image_from_camera=K,
                width=round(K[0, 2] * 2),
                height=round(K[1, 2] * 2),
                camera_xyz=rr.ViewCoordinates.RDF,
                parent_frame=HAND_CAMERA_FRAME,
                child_frame=HAND_IMAGE_FRAME,
            ),
            rr.CoordinateFrame(HAND_IMAGE_FRAME),
            static=True,
        )

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                if isinstance(item, Tick):
                    cpu = time.thread_time()
                    self._log_tick(item)
                    self.tick_cpu_s += time.thread_time() - cpu
                    self.ticks_logged += 1
                elif isinstance(item, ScenePoses):
                    self._log_scene_poses(item)
                elif isinstance(item, EpisodeReset):
                    self._log_reset(item)
                else:
                    self._log_event(item)
                self.sent += 1
            except Exception as exc:
                log.warning("Rerun logging failed: %s", exc)

    def _image(self, pixels: np.ndarray) -> Any:
        """A camera image as logged: JPEG unless raw images were asked for (JPEG takes
        8-bit RGB or grey only)."""
        image = self._rr.Image(pixels)
        if (
            self.settings.raw_images
            or pixels.dtype != np.uint8
            or (pixels.ndim == 3 and pixels.shape[2] != 3)
        ):
            return image
        return image.compress(jpeg_quality=self.settings.jpeg_quality)

    def _log_tick(self, t: Tick) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=t.time)
        self._set_sequence(TICK, t.tick)
        if t.episode_tick >= 0:
            self._set_sequence(EPISODE_TICK, t.episode_tick)
        if t.static_image is not None:
            rec.log("world/static_camera/image", self._image(t.static_image))
        if t.ego_image is not None:
            rec.log("world/hand_camera/image", self._image(t.ego_image))
        if len(t.markers_cam):
            rec.log(
                "world/static_camera/markers",
                rr.Points3D(
                    t.markers_cam,
                    radii=0.012,
                    colors=[255, 0, 255],
                    labels=[t.markers_label] * len(t.markers_cam),
                ),
            )
        rec.log("robot/q", rr.Scalars(np.asarray(t.q[:7], np.float64)))
        rec.log("robot/dq/target", rr.Scalars(np.asarray(t.target[:7], np.float64)))
        rec.log("robot/dq/smoothed", rr.Scalars(np.asarray(t.commanded[:7], np.float64)))
        rec.log("robot/gripper/width_m", rr.Scalars(float(t.gripper_width)))
        rec.log("robot/gripper/command", rr.Scalars(float(t.gripper_command)))
        for stage, ms in t.latency_ms.items():
            rec.log(f"latency/{stage}", rr.Scalars(float(ms)))
        rec.log("latency/deadline_miss", rr.Scalars(1.0 if t.deadline_missed else 0.0))
        self._log_joints(t)

    def _set_sequence(self, timeline: str, value: int) -> None:
        """Set a sequence timeline for what follows, and remember it for send_columns."""
        self._rec.set_time(timeline, sequence=value)
        self._sequences[timeline] = value

    def _log_joints(self, t: Tick) -> None:
        """The arm's and the fingers' joint transforms at this tick, one row each, computed
        by the URDF tree in one batch and sent as columns: a third of this thread's time
        that logging each joint's Transform3D alone took (bench/bench_telemetry.py)."""
        if self._tree is None:
            return
        import pyarrow as pa  # noqa: PLC0415 (Rerun's own dependency)

        rr = self._rr
        finger = finger_position(t.gripper_width)
        value = {n: float(t.q[i]) for i, n in enumerate(FRANKA_JOINTS)}
        value |= {n: finger for n in FINGER_JOINTS}
        names = self._joint_names
        rows = self._tree.compute_joint_transform_batches(
            self._joint_names_arrow,  # built once
            pa.array([[value[n] for n in names]], pa.list_(pa.float64())),
        ).values  # one struct per joint
        n = len(rows)
        columns = rr.Transform3D.columns(
            translation=rows.field("translation").flatten().to_numpy().reshape(n, 3),
            quaternion=rows.field("quaternion").flatten().to_numpy().reshape(n, 4),
            parent_frame=rows.field("parent_frame").to_pylist(),
            child_frame=rows.field("child_frame").to_pylist(),
        )
        indexes = [rr.TimeColumn(TIMELINE, duration=np.full(n, t.time))]
        indexes += [rr.TimeColumn(k, sequence=np.full(n, v)) for k, v in self._sequences.items()]
        self._rec.send_columns("world/robot/transforms", indexes=indexes, columns=columns)

    def _log_reset(self, r: EpisodeReset) -> None:
        """The scene's objects at their initial poses, replacing the last episode's, and
        the marked objects' true markers.

        Each object has a frame of its own (``scene_<name>``), placed in the base frame by
        a transform on its entity; its shape and its true marker sit at that frame's
        origin. :class:`ScenePoses` then move the object by that transform alone."""
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=r.time)
        self._set_sequence(EPISODE, r.episode)
        self._set_sequence(EPISODE_TICK, 0)
        for path in self._scene_paths:  # the last episode's objects go, markers and all
            rec.log(path, rr.Clear(recursive=False))
        self._scene_paths = []
        self._scene_frames = {}
        self._scene_logged = {}
        self._scene_episode = r.episode
        marked = set(r.marked)
        for o in r.objects:
            entity = _entity_name(o.name)
            path, frame = f"world/scene/{entity}", f"scene_{entity}"
            self._scene_paths.append(path)
            self._scene_frames[o.name] = (path, frame)
            yaw_quaternion = [0.0, 0.0, float(np.sin(o.yaw / 2)), float(np.cos(o.yaw / 2))]
            self._scene_logged[o.name] = np.array([*o.position, *yaw_quaternion])
            rec.log(
                path,
                self._object_transform(frame, o.position, yaw_quaternion),
                _shape(rr, o),
                rr.CoordinateFrame(frame),
            )
            if o.name in marked:
                self._scene_paths.append(f"{path}/true_marker")
                rec.log(
                    f"{path}/true_marker",
                    rr.Points3D(
                        [[0.0, 0.0, 0.0]],
                        radii=0.012,
                        colors=[0, 255, 0],
                        labels=[f"{o.name} (true)"],
                    ),
                    rr.CoordinateFrame(frame),
                )

    def _object_transform(self, frame: str, position: Any, quaternion_xyzw: Any) -> Any:
        return self._rr.Transform3D(
            translation=position,
            quaternion=self._rr.Quaternion(xyzw=quaternion_xyzw),
            parent_frame=BASE_FRAME,
            child_frame=frame,
        )

    def _log_scene_poses(self, p: ScenePoses) -> None:
        """Move the last reset's objects (and their true markers) to where the simulator
        says they are, those that moved since they were last logged; poses of another
        episode or of objects the reset did not name are ignored."""
        if p.state.episode != self._scene_episode:
            self.scene_poses_ignored += len(p.state.objects)
            return
        rec = self._rec
        rec.set_time(TIMELINE, duration=p.time)
        self._set_sequence(EPISODE, p.state.episode)
        for o in p.state.objects:
            where = self._scene_frames.get(o.name)
            if where is None:
                self.scene_poses_ignored += 1
                continue
            pose = np.array([*o.position, *o.orientation])
            change = np.abs(pose - self._scene_logged[o.name])
            if change[:3].max() <= SCENE_MOVE_M and change[3:].max() <= SCENE_TURN:
                continue
            self._scene_logged[o.name] = pose
            rec.log(where[0], self._object_transform(where[1], o.position, o.orientation))

    def _log_event(self, e: Event) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=e.time)
        if e.episode >= 0:  # the ticks that follow belong to this episode
            self._set_sequence(EPISODE, e.episode)
        rec.log("events", rr.TextLog(e.text, level=e.level))
        if e.success is not None:
            rec.log("episode/success", rr.Scalars(1.0 if e.success else 0.0))


def _shape(rr: Any, o: SceneObject) -> Any:
    """An object's shape, centred at the origin of its own frame (its pose is the frame's)."""
    color = [round(c * 255) for c in o.rgba]
    if o.shape == "box":
        return rr.Boxes3D(
            half_sizes=[np.asarray(o.size) / 2],
            centers=[[0.0, 0.0, 0.0]],
            colors=[color],
            fill_mode="solid",
            labels=[o.name],
        )
    if o.shape == "sphere":
        return rr.Ellipsoids3D(
            half_sizes=[[o.size[0] / 2] * 3],
            centers=[[0.0, 0.0, 0.0]],
            colors=[color],
            fill_mode="solid",
            labels=[o.name],
        )
    return rr.Cylinders3D(  # along the frame's z, as PyBullet's
        lengths=[o.size[2]],
        radii=[o.size[0] / 2],
        centers=[[0.0, 0.0, 0.0]],
        colors=[color],
        fill_mode="solid",
        labels=[o.name],
    )
