"""Live traces to Rerun, never in the way of control.

The control loop hands small records to :class:`Telemetry` (``put`` never blocks); a
thread of its own turns them into Rerun calls. When the queue is full, records are dropped
and counted: a stalled viewer or a slow network costs telemetry, not control.

Modes: ``spawn`` opens a viewer on this computer (refused without the viewer on PATH or
without a display), ``serve`` starts a gRPC server on 127.0.0.1:9876 (another address
only when asked for: ``--rerun-bind``; from a laptop, tunnel it:
``ssh -L 9876:localhost:9876 ROBOT``, then ``rerun rerun+http://localhost:9876/proxy``),
``save:PATH`` writes a .rrd file, ``off`` does nothing.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import queue
import shutil
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

TIMELINE = "time"  # seconds since the run started
TICK = "tick"  # policy tick number, counted over the whole run
EPISODE = "episode"  # the driver's episode number, set by each episode's events
# The robot's base frame in the URDF. The model's "world" (where its fixed cameras stand,
# world_from_camera) is the robot's base frame: the simulator stands the base at the origin.
BASE_FRAME = "panda_link0"
STATIC_CAMERA_FRAME = "static_camera"
STATIC_IMAGE_FRAME = "static_camera/image"
QUEUE_SIZE = 256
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
    latency_ms: dict[str, float] = field(default_factory=dict)
    deadline_missed: bool = False
    static_image: np.ndarray | None = None  # only when a new frame arrived
    ego_image: np.ndarray | None = None


@dataclass
class Event:
    time: float
    text: str
    level: str = "INFO"
    episode: int = -1
    success: bool | None = None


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


class Telemetry:
    def __init__(
        self,
        settings: TelemetrySettings,
        static_K: np.ndarray | None,
        static_pose: np.ndarray | None,
        application: str = "civil",
    ) -> None:
        self.settings = settings
        self.dropped = 0
        self.sent = 0
        self._queue: queue.Queue[Tick | Event | None] = queue.Queue(maxsize=QUEUE_SIZE)
        self._thread: threading.Thread | None = None
        self._rr: Any = None
        if settings.mode == "off":
            return
        import rerun as rr  # noqa: PLC0415

        self._rr = rr
        self._rec = rr.RecordingStream(application)
        if settings.mode == "spawn":
            settings.check()
            self._rec.spawn()
        elif settings.mode == "serve":
            sink = rr.GrpcServerSink(bind_ip=settings.bind, port=settings.grpc_port)
            self._rec.set_sinks(sink)
            url = sink.uri() if callable(sink.uri) else sink.uri
            log.warning("Rerun: connect a viewer with `rerun %s`", url)
        else:
            assert settings.path is not None
            settings.path.parent.mkdir(parents=True, exist_ok=True)
            self._rec.save(str(settings.path))
        self._send_blueprint()
        self._log_static(static_K, static_pose)
        self._thread = threading.Thread(target=self._run, name="civil-telemetry", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ control side (never blocks)

    def put(self, item: Tick | Event) -> None:
        if self._rr is None:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def close(self, timeout: float = 5.0) -> None:
        if self._thread is None:
            return
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)
        self._rec.flush(timeout_sec=timeout)  # a viewer that never connected must not hang us
        if self.settings.mode == "save":
            self._rec.disconnect()

    # ------------------------------------------------------------ telemetry thread

    def _send_blueprint(self) -> None:
        import rerun.blueprint as rrb  # noqa: PLC0415

        bp = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="static camera", origin="world/static_camera/image"),
                    rrb.Spatial2DView(name="hand camera", origin="cameras/ego"),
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
        self._joints: dict[str, Any] = {}
        # One transform tree for the 3D view: its origin ("world") is the robot's base
        # frame, and the camera and the markers hang from it by named frames.
        rec.log("world", rr.CoordinateFrame(BASE_FRAME), static=True)
        urdf = franka_urdf()
        if urdf is not None:
            try:
                tree = load_urdf_tree(rr, urdf, "world/robot")
                tree.log_to_recording(rec)  # meshes as static assets, once
                self._joints = {
                    j.name: j for j in tree.joints() if j.name in FRANKA_JOINTS + FINGER_JOINTS
                }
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
        for i in range(7):
            rec.log(
                f"robot/dq/target/j{i + 1}", rr.SeriesLines(names=f"target j{i + 1}"), static=True
            )
            rec.log(
                f"robot/dq/smoothed/j{i + 1}",
                rr.SeriesLines(names=f"smoothed j{i + 1}"),
                static=True,
            )

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                if isinstance(item, Tick):
                    self._log_tick(item)
                else:
                    self._log_event(item)
                self.sent += 1
            except Exception as exc:
                log.warning("Rerun logging failed: %s", exc)

    def _log_tick(self, t: Tick) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=t.time)
        rec.set_time(TICK, sequence=t.tick)
        if t.static_image is not None:
            rec.log("world/static_camera/image", rr.Image(t.static_image))
        if t.ego_image is not None:
            rec.log("cameras/ego", rr.Image(t.ego_image))
        if len(t.markers_cam):
            rec.log(
                "world/static_camera/markers",
                rr.Points3D(t.markers_cam, radii=0.012, colors=[255, 0, 255]),
            )
        for i in range(7):
            rec.log(f"robot/q/j{i + 1}", rr.Scalars(float(t.q[i])))
            rec.log(f"robot/dq/target/j{i + 1}", rr.Scalars(float(t.target[i])))
            rec.log(f"robot/dq/smoothed/j{i + 1}", rr.Scalars(float(t.commanded[i])))
        rec.log("robot/gripper/width_m", rr.Scalars(float(t.gripper_width)))
        rec.log("robot/gripper/command", rr.Scalars(float(t.gripper_command)))
        for stage, ms in t.latency_ms.items():
            rec.log(f"latency/{stage}", rr.Scalars(float(ms)))
        rec.log("latency/deadline_miss", rr.Scalars(1.0 if t.deadline_missed else 0.0))
        for i, name in enumerate(FRANKA_JOINTS):
            joint = self._joints.get(name)
            if joint is not None:
                rec.log("world/robot/transforms", joint.compute_transform(float(t.q[i])))
        for name in FINGER_JOINTS:
            joint = self._joints.get(name)
            if joint is not None:
                rec.log("world/robot/transforms", joint.compute_transform(t.gripper_width / 2))

    def _log_event(self, e: Event) -> None:
        rr, rec = self._rr, self._rec
        rec.set_time(TIMELINE, duration=e.time)
        if e.episode >= 0:  # the ticks that follow belong to this episode
            rec.set_time(EPISODE, sequence=e.episode)
        rec.log("events", rr.TextLog(e.text, level=e.level))
        if e.success is not None:
            rec.log("episode/success", rr.Scalars(1.0 if e.success else 0.0))
