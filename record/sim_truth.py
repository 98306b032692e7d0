"""Ground truth from the simulator, for the markers and boxes of a simulated recording
(docs/protocol.md, "Simulator ground truth").

A camera image says nothing of where the marked objects are or which pixels are whose;
``civil-collect`` reads both from the simulator in-process. Over the protocol the
simulator publishes, with every camera frame, the pose snapshot it rendered that frame
from, on the sim-only key ``civil/<robot>/sim/truth`` (:class:`Truth`, JSON). The
recorder mirrors the scene in a PyBullet client of its own (:class:`SimMirror`), applies
the snapshot of each recorded frame and renders the segmentation there, and annotates
the frame exactly as ``civil-collect`` does (``civil.sim_robot.collect.Annotator``).

``python -m civil.record.sim_truth`` is civil-sim plus that key (``civil-record --robot
sim`` starts it): the simulator's driver with its render process wrapped, so that the
driver's own code is unchanged.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

ARM_AND_FINGERS = 9  # joint positions at the head of a snapshot


def truth_key(robot: str) -> str:
    return f"civil/{robot}/sim/truth"


@dataclass(frozen=True)
class Truth:
    """What the simulator rendered one frame from."""

    frame_seq: int  # the CAMERA_FRAME seq of the frames rendered from it
    episode: int  # resets served when it was rendered (DRIVER_STATUS.episode)
    objects: tuple[str, ...]  # scene objects, in the order of ``poses``
    poses: np.ndarray  # 9 joint positions (7 arm rad, 2 fingers m), then per object 7:
    # x y z (m, world frame) and a quaternion x y z w

    def encode(self) -> bytes:
        return json.dumps(
            {
                "frame_seq": self.frame_seq,
                "episode": self.episode,
                "objects": list(self.objects),
                "poses": self.poses.tolist(),
            }
        ).encode()

    @classmethod
    def decode(cls, data: bytes) -> Truth:
        from civil.runtime.protocol import ProtocolError  # noqa: PLC0415

        try:
            doc = json.loads(data)
            poses = np.asarray(doc["poses"], dtype=np.float64)
            objects = tuple(str(n) for n in doc["objects"])
            if poses.shape != (ARM_AND_FINGERS + 7 * len(objects),):
                raise ValueError(f"{poses.shape[0]} numbers for {len(objects)} objects")
            if not np.all(np.isfinite(poses)):
                raise ValueError("NaN or infinity in the poses")
            return cls(int(doc["frame_seq"]), int(doc["episode"]), objects, poses)
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"bad sim truth message: {exc}") from None


# ---------------------------------------------------------------- the driver side


class _TruthRender:
    """The driver's render process, publishing each snapshot it is asked to render."""

    def __init__(self, inner, publisher, scene, episode) -> None:
        self._inner = inner
        self._pub = publisher
        self._objects = tuple(o.name for o in scene.objects)
        self._episode = episode  # () -> resets served: the driver's scene version
        self._rendered_episode = 0
        self._seq = 0  # the camera loop numbers its frames by the renders that succeed

    def set_scene(self, scene) -> None:
        # The camera loop calls this after a reset, before it renders the new scene.
        self._objects = tuple(o.name for o in scene.objects)
        self._rendered_episode = self._episode()
        self._inner.set_scene(scene)

    def render(self, snapshot: np.ndarray):
        frames = self._inner.render(snapshot)
        self._seq += 1
        poses = np.asarray(snapshot, np.float64)
        self._pub.put(Truth(self._seq, self._rendered_episode, self._objects, poses).encode())
        return frames

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


def with_truth(driver):
    """Make a ``SimDriver`` publish :class:`Truth` with each frame; returns it."""
    if driver._render is not None:
        publisher = driver._endpoint.session.declare_publisher(truth_key(driver.config.robot))
        driver._render = _TruthRender(
            driver._render, publisher, driver.world.scene, lambda: driver._scene_version
        )
    return driver


def main(argv: list[str] | None = None) -> int:
    """civil-sim's command line, its driver publishing the ground truth."""
    from civil.sim_robot import cli  # noqa: PLC0415
    from civil.sim_robot import driver as driver_module  # noqa: PLC0415

    original = driver_module.SimDriver
    driver_module.SimDriver = lambda config, scene=None: with_truth(original(config, scene))
    try:
        return cli.main(argv)
    finally:
        driver_module.SimDriver = original


# ---------------------------------------------------------------- the recorder side


class SimMirror:
    """A PyBullet copy of the simulated scene, to render segmentations from snapshots."""

    def __init__(self) -> None:
        import pybullet as pb  # noqa: PLC0415

        from civil.sim_robot.scene import Scene  # noqa: PLC0415
        from civil.sim_robot.world import World  # noqa: PLC0415

        self._pb = pb
        self.client = pb.connect(pb.DIRECT)
        self.world = World.create(self.client, Scene(), with_dynamics=False)

    def load(self, scene) -> None:
        self.world.load_scene(scene)

    def observe(self, truth: Truth):
        """Apply a snapshot; the segmentations and camera poses it was rendered with, as
        the fields ``Annotator.frame`` reads of an observation."""
        from civil.sim_robot.world import (  # noqa: PLC0415
            EGO_CAMERA,
            STATIC_CAMERA,
            static_camera_pose,
        )

        if truth.objects != tuple(self.world.objects):
            raise ValueError(
                f"the snapshot's objects {truth.objects} are not the mirrored scene's "
                f"{tuple(self.world.objects)}"
            )
        self.world.apply(truth.poses)
        ego_pose = self.world.ego_camera_pose()
        _, static_seg = self.world.render(STATIC_CAMERA, static_camera_pose())
        _, ego_seg = self.world.render(EGO_CAMERA, ego_pose)
        return _Segmented(static_seg, ego_seg, ego_pose)

    def close(self) -> None:
        self._pb.disconnect(self.client)


@dataclass(frozen=True)
class _Segmented:
    static_seg: np.ndarray
    ego_seg: np.ndarray
    ego_pose: np.ndarray


if __name__ == "__main__":
    import sys

    sys.exit(main())
