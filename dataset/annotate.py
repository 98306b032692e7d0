"""What the human's markers and words give each frame: marker readings b, the boxes of the
task-relevant objects, and the masks built from them.

In the simulator the marker readings are the ground-truth poses of the marked objects in
the static camera's frame (as in the paper's simulations); boxes come from PyBullet's
segmentation mask. Real recordings get their readings from ``civil.dataset.aruco`` instead.
Only numpy and OpenCV are needed: a segmentation is any integer image of object ids.
"""

from __future__ import annotations

import cv2
import numpy as np

MIN_VISIBLE_PX = 4  # an object with fewer visible pixels counts as not seen
BOX_PAD_PX = 2


def marker_readings(
    object_poses: list[tuple[np.ndarray, np.ndarray]],
    visible: list[bool],
    world_from_camera: np.ndarray,
) -> np.ndarray:
    """b: for each marked object [x, y, z, rx, ry, rz], its position (m) and rotation vector
    (rad) in the camera frame (OpenCV axes); NaN for an object the camera does not see.

    ``object_poses`` are (position (3,), rotation (3, 3)) in the world frame.
    """
    camera_from_world = np.linalg.inv(world_from_camera)
    out = np.full((len(object_poses), 6), np.nan, dtype=np.float32)
    for i, ((p, r), seen) in enumerate(zip(object_poses, visible, strict=True)):
        if not seen:
            continue
        out[i, :3] = camera_from_world[:3, :3] @ p + camera_from_world[:3, 3]
        rvec, _ = cv2.Rodrigues(camera_from_world[:3, :3] @ r)
        out[i, 3:] = rvec.ravel()
    return out.reshape(-1)


def boxes(segmentation: np.ndarray, body_ids: list[int], pad: int = BOX_PAD_PX) -> np.ndarray:
    """(K, 4) float32 [x0, y0, x1, y1] pixel boxes (x1, y1 exclusive) of each body in a
    segmentation image, grown by ``pad`` px; NaN rows for bodies not visible."""
    h, w = segmentation.shape
    out = np.full((len(body_ids), 4), np.nan, dtype=np.float32)
    for i, body in enumerate(body_ids):
        ys, xs = np.nonzero(segmentation == body)
        if len(xs) < MIN_VISIBLE_PX:
            continue
        out[i] = (
            max(xs.min() - pad, 0),
            max(ys.min() - pad, 0),
            min(xs.max() + 1 + pad, w),
            min(ys.max() + 1 + pad, h),
        )
    return out


def visible(segmentation: np.ndarray, body_ids: list[int]) -> list[bool]:
    counts = np.bincount(
        segmentation[segmentation >= 0].ravel(), minlength=max(body_ids, default=0) + 1
    )
    return [bool(counts[b] >= MIN_VISIBLE_PX) if b < len(counts) else False for b in body_ids]


def mask_from_boxes(shape: tuple[int, int], box_rows: np.ndarray) -> np.ndarray:
    """(H, W) uint8: 1 inside any of the boxes, 0 elsewhere (NaN boxes are skipped)."""
    mask = np.zeros(shape, dtype=np.uint8)
    for x0, y0, x1, y1 in box_rows:
        if np.isnan(x0):
            continue
        mask[int(y0) : int(y1), int(x0) : int(x1)] = 1
    return mask


def apply_mask(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """y': the image with every pixel outside the mask set to zero."""
    return image * mask[..., None].astype(image.dtype)


def nearest_objects(
    marker_positions: list[np.ndarray], objects: dict[str, np.ndarray]
) -> list[str]:
    """For each marker (world position, m) the name of the object whose centre is nearest:
    the paper also keeps the boxes of the objects a marker sits on."""
    names = list(objects)
    centres = np.stack([objects[n] for n in names])
    return [names[int(np.argmin(np.linalg.norm(centres - m, axis=1)))] for m in marker_positions]
