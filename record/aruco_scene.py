"""Markers, boxes and masks of a real scene, from ArUco marker cubes seen by the cameras
(``civil-record --markers aruco --calibration FILE``; the file: ``calibration.py``).

Per recorded frame:

- markers b: for each marker cube (the calibration's order) its pose in the static
  camera's frame from every face the static camera shows (``civil.dataset.aruco``:
  ``detect_markers`` then ``cube_pose``): [x, y, z] m and a rotation vector rad, OpenCV
  camera axes, which is what the simulator's readings hold (``civil.dataset.annotate
  .marker_readings``: the marked object's pose in the static camera's frame); NaN where
  the static camera shows none of the cube's markers;
- images: both cameras' frames with every marker they show inpainted out
  (``inpaint_markers``), so that the encoders never learn to look for them;
- boxes: each object of the box order, where a cube's pose is known (from the static
  camera, else from the hand camera's own view of it), as the box around its 8 projected
  corners, grown by ``BOX_PAD_PX`` and clipped to the image; NaN where the pose is not
  known or the cube is out of view. An object without markers has no pose: NaN boxes;
- masks: 1 inside the boxes of the episode's relevant objects: those the prompts name
  (the language grounding of ``civil-collect``, over the calibration's objects) and every
  marker cube, as the simulator's relevant set is the named objects and those nearest a
  marker;
- ego_pose: base-from-flange (the arm's kinematics at the frame's joint state) times the
  calibration's flange_from_camera.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from civil.dataset.annotate import BOX_PAD_PX, mask_from_boxes
from civil.dataset.aruco import MarkerCube, cube_pose, detect_markers, inpaint_markers
from civil.dataset.format import CameraInfo, DatasetMeta
from civil.record.calibration import Calibration, CameraCalibration
from civil.record.kinematics import flange_from_hand, flange_pose

MAX_TILT_DEG = 70.0  # a face seen more obliquely than this is left out of a cube's pose
MAX_REPROJECTION_PX = 2.0  # ... and so is one whose corners its pose misses by more
MIN_DEPTH_M = 0.02  # a cube corner nearer the camera than this: no box

Library = list[list]  # [[name, category, rgba], ...]: what the grounding helper reads


@dataclass(frozen=True)
class Annotated:
    static_image: np.ndarray  # (H, W, 3) uint8, markers inpainted
    ego_image: np.ndarray
    markers: np.ndarray  # (6 * cubes,) float32
    static_boxes: np.ndarray  # (K, 4) float32
    ego_boxes: np.ndarray
    static_mask: np.ndarray  # (H, W) uint8
    ego_mask: np.ndarray
    ego_pose: np.ndarray  # (4, 4) float32


class ArucoAnnotator:
    def __init__(
        self,
        calibration: Calibration,
        ground: Callable[[list[str], Library], tuple[str, ...]],
    ) -> None:
        self.calibration = calibration
        self._ground = ground
        self.marked = tuple(c.name for c in calibration.cubes)
        self.box_order = tuple(sorted(o.name for o in calibration.objects))
        self.library: Library = [[o.name, o.category, list(o.rgba)] for o in calibration.objects]

    def meta(self, task: str, control_hz: float) -> DatasetMeta:
        s, e = self.calibration.static, self.calibration.ego
        return DatasetMeta(
            task=task,
            frame_rate_hz=control_hz,
            cameras={
                "static": CameraInfo(s.width, s.height, s.K.tolist(), s.pose.tolist()),
                "ego": CameraInfo(
                    e.width,
                    e.height,
                    e.K.tolist(),
                    None,
                    (np.linalg.inv(flange_from_hand()) @ e.pose).tolist(),  # in panda_hand
                ),
            },
            marked=self.marked,
            relevant=self.box_order,
        )

    def relevant(self, prompts: list[str]) -> tuple[str, ...]:
        return tuple(sorted(set(self._ground(list(prompts), self.library)) | set(self.marked)))

    def frame(
        self, static: np.ndarray, ego: np.ndarray, q: np.ndarray, relevant: tuple[str, ...]
    ) -> Annotated:
        cal = self.calibration
        config = cal.markers
        ego_pose = flange_pose(q) @ cal.ego.pose
        static_dets = detect_markers(static, cal.static.K, cal.static.dist, config)
        ego_dets = detect_markers(ego, cal.ego.K, cal.ego.dist, config)
        b = np.full((len(self.marked), 6), np.nan, np.float32)
        world: dict[str, np.ndarray] = {}  # name -> world_from_object
        for i, (cube, pose) in enumerate(
            zip(cal.cubes, self._cube_poses(static_dets), strict=True)
        ):
            if pose is not None:
                b[i] = np.concatenate([pose[:3, 3], cv2.Rodrigues(pose[:3, :3])[0].ravel()])
                world[cube.name] = cal.static.pose @ pose
                continue
            seen_by_hand = _pose(ego_dets, cube)
            if seen_by_hand is not None:
                world[cube.name] = ego_pose @ seen_by_hand
        cubes = {c.name: c for c in cal.cubes}
        static_boxes = self._boxes(world, cubes, cal.static, cal.static.pose)
        ego_boxes = self._boxes(world, cubes, cal.ego, ego_pose)
        keep = [i for i, n in enumerate(self.box_order) if n in relevant]
        return Annotated(
            static_image=inpaint_markers(static, static_dets),
            ego_image=inpaint_markers(ego, ego_dets),
            markers=b.reshape(-1),
            static_boxes=static_boxes,
            ego_boxes=ego_boxes,
            static_mask=mask_from_boxes((cal.static.height, cal.static.width), static_boxes[keep]),
            ego_mask=mask_from_boxes((cal.ego.height, cal.ego.width), ego_boxes[keep]),
            ego_pose=ego_pose.astype(np.float32),
        )

    def static_markers(self, static: np.ndarray) -> np.ndarray:
        """(cubes, 3): each marker cube's position in the static camera's frame (m) as the
        camera sees it now, NaN where unseen: what the live view shows while recording."""
        cal = self.calibration
        dets = detect_markers(static, cal.static.K, cal.static.dist, cal.markers)
        out = np.full((len(cal.cubes), 3), np.nan)
        for i, pose in enumerate(self._cube_poses(dets)):
            if pose is not None:
                out[i] = pose[:3, 3]
        return out

    def _cube_poses(self, detections: list) -> list[np.ndarray | None]:
        """camera_from_object of each marker cube in file order; None where none of its
        faces is in ``detections``."""
        return [_pose(detections, cube) for cube in self.calibration.cubes]

    def _boxes(
        self,
        world: dict[str, np.ndarray],
        cubes: dict[str, MarkerCube],
        camera: CameraCalibration,
        world_from_camera: np.ndarray,
    ) -> np.ndarray:
        out = np.full((len(self.box_order), 4), np.nan, np.float32)
        camera_from_world = np.linalg.inv(world_from_camera)
        for i, name in enumerate(self.box_order):
            if name in world:
                out[i] = _box(camera_from_world @ world[name], cubes[name].edge_length_m, camera)
        return out


def _pose(detections: list, cube: MarkerCube) -> np.ndarray | None:
    """camera_from_object (4, 4) of ``cube`` from ``detections``; None if none of its faces."""
    pose = cube_pose(detections, cube, MAX_REPROJECTION_PX, MAX_TILT_DEG)
    if pose is None:
        return None
    out = np.eye(4)
    out[:3, :3] = pose.rotation_matrix()
    out[:3, 3] = pose.position
    return out


_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def _box(camera_from_object: np.ndarray, edge_m: float, camera: CameraCalibration) -> np.ndarray:
    """[x0, y0, x1, y1] px (x1, y1 exclusive) around the cube's projected corners, grown by
    ``BOX_PAD_PX`` and clipped to the image; NaN if a corner is behind or at the camera or
    the box misses the image."""
    corners = _CORNERS * (edge_m / 2.0) @ camera_from_object[:3, :3].T + camera_from_object[:3, 3]
    if corners[:, 2].min() < MIN_DEPTH_M:
        return np.full(4, np.nan, np.float32)
    px, _ = cv2.projectPoints(corners, np.zeros(3), np.zeros(3), camera.K, camera.dist)
    px = px.reshape(-1, 2)
    x0 = max(np.floor(px[:, 0].min()) - BOX_PAD_PX, 0)
    y0 = max(np.floor(px[:, 1].min()) - BOX_PAD_PX, 0)
    x1 = min(np.ceil(px[:, 0].max()) + 1 + BOX_PAD_PX, camera.width)
    y1 = min(np.ceil(px[:, 1].max()) + 1 + BOX_PAD_PX, camera.height)
    if x1 <= x0 or y1 <= y0:
        return np.full(4, np.nan, np.float32)
    return np.array([x0, y0, x1, y1], np.float32)
