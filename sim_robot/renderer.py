"""Camera rendering in a second process, so that rendering never stalls physics.

PyBullet's ``getCameraImage`` holds the interpreter while it renders (measured: a 240 Hz
physics thread stalled for up to 36 ms when a second thread rendered). The render process
owns its own DIRECT client with a copy of the world and mirrors the physics client's poses
from snapshots sent over a pipe; it sends the pixels back.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
from dataclasses import dataclass
from multiprocessing.connection import Connection

import numpy as np

from civil.sim_robot.scene import Scene
from civil.sim_robot.world import EGO_CAMERA, STATIC_CAMERA, CameraSpec, static_camera_pose

log = logging.getLogger(__name__)

CAMERAS: tuple[CameraSpec, ...] = (STATIC_CAMERA, EGO_CAMERA)


@dataclass(frozen=True)
class RenderedFrames:
    """One RGB image per camera in ``CAMERAS`` order, (H, W, 3) uint8."""

    images: tuple[np.ndarray, ...]


def _serve(conn: Connection, scene_json: str) -> None:
    import pybullet as pb  # noqa: PLC0415  (only the render process needs it)

    from civil.sim_robot.world import World  # noqa: PLC0415

    client = pb.connect(pb.DIRECT)
    world = World.create(client, Scene.from_json(scene_json), with_dynamics=False)
    static_pose = static_camera_pose()
    while True:
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            break
        if kind == "quit":
            break
        if kind == "scene":
            world.load_scene(Scene.from_json(payload))
            continue
        world.apply(payload)
        for cam in CAMERAS:
            pose = static_pose if cam is STATIC_CAMERA else world.ego_camera_pose()
            rgb, _ = world.render(cam, pose)
            conn.send_bytes(rgb.tobytes())
    pb.disconnect(client)


class RenderProcess:
    """Client side of the render process. Not thread-safe: one caller at a time."""

    def __init__(self, scene: Scene) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, scene.to_json()), daemon=True, name="civil-render"
        )
        self._proc.start()
        child.close()

    def set_scene(self, scene: Scene) -> None:
        self._conn.send(("scene", scene.to_json()))

    def render(self, snapshot: np.ndarray) -> RenderedFrames:
        """Render every camera for the poses in ``snapshot`` (see ``World.poses``)."""
        self._conn.send(("render", snapshot))
        images = []
        for cam in CAMERAS:
            raw = self._conn.recv_bytes()
            images.append(np.frombuffer(raw, dtype=np.uint8).reshape(cam.height, cam.width, 3))
        return RenderedFrames(tuple(images))

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def terminate(self) -> None:
        """End the process now; a thread blocked in :meth:`render` gets ``EOFError``."""
        self._proc.terminate()
        self._proc.join(timeout=1.0)

    def close(self, timeout: float = 0.5) -> None:
        with contextlib.suppress(OSError):
            self._conn.send(("quit", None))
        self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout)
        self._conn.close()
