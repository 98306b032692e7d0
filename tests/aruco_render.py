"""Synthetic camera images of ArUco markers at known poses, for the marker tests
(tests/dataset/test_aruco.py) and civil-record's (tests/record/).

Each marker's texture (``cv2.aruco.generateImageMarker`` plus a white margin) is warped by the
homography of its projected 3-D corners at 4x resolution onto a smooth textured grey
background, averaged down (``INTER_AREA``), blurred (Gaussian, 0.7 px) and given noise (2 grey
levels). K is a 640 x 480 pinhole camera (f = 600 px, no distortion). Without blur and noise
the black square's edges fall exactly on the projected corners
(tests/dataset/test_aruco.py::test_renderer_is_exact).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from civil.dataset.aruco import MarkerConfig, MarkerCube

W, H = 640, 480
K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
SUPERSAMPLE = 4
CELL_PX = 24  # texture px per marker bit
BLUR_PX = 0.7  # Gaussian sigma, in image px
NOISE = 2.0  # grey levels, standard deviation
CONFIG = MarkerConfig()  # DICT_4X4_50, 25 mm


def rot(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle_rad)
    return R


def background(seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8: a smooth grey gradient with blurred low-contrast blobs."""
    return _background(seed).copy()


@functools.lru_cache(maxsize=64)
def _background(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    base = 110.0 + 40.0 * xx / W + 20.0 * yy / H
    blobs = cv2.GaussianBlur(rng.normal(0.0, 60.0, (H, W)), (0, 0), 9.0)
    grey = base + blobs
    bgr = np.stack([grey * 0.95, grey, grey * 1.05], axis=2)
    return np.clip(bgr, 0, 255).astype(np.uint8)


def face_texture(marker_id: int, margin_cells: float) -> np.ndarray:
    """(S, S) uint8: the marker (6 x 6 cells with its black border) inside a white margin."""
    marker_px = 6 * CELL_PX
    marker = cv2.aruco.generateImageMarker(CONFIG.aruco_dictionary(), marker_id, marker_px, 1)
    pad = round(margin_cells * CELL_PX)
    return cv2.copyMakeBorder(marker, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def draw_square(
    hi: np.ndarray, texture: np.ndarray, side_m: float, R: np.ndarray, t: np.ndarray
) -> None:
    """Paint ``texture`` (a square of ``side_m`` centred on the frame origin, in the marker's
    x-y plane, image-up = marker +y) at pose (R, t) into the supersampled image ``hi``."""
    k = SUPERSAMPLE
    K_hi = K.copy()
    K_hi[:2, :2] *= k
    K_hi[:2, 2] = k * (K[:2, 2] + 0.5) - 0.5  # pixel centres at integers in both images
    h = side_m / 2.0
    corners_3d = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    projected, _ = cv2.projectPoints(corners_3d, cv2.Rodrigues(R)[0], t, K_hi, None)
    s = texture.shape[0]
    src = np.array([[-0.5, -0.5], [s - 0.5, -0.5], [s - 0.5, s - 0.5], [-0.5, s - 0.5]])
    dst = projected.reshape(4, 2)
    # Warp only into the square's bounding box (the whole image is 16x larger than it).
    x0, y0 = np.maximum(np.floor(dst.min(axis=0)).astype(int) - 2, 0)
    x1, y1 = np.minimum(np.ceil(dst.max(axis=0)).astype(int) + 3, [hi.shape[1], hi.shape[0]])
    M = cv2.getPerspectiveTransform(src.astype(np.float32), (dst - [x0, y0]).astype(np.float32))
    size = (int(x1 - x0), int(y1 - y0))
    warped = cv2.warpPerspective(texture, M, size, flags=cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.full_like(texture, 255), M, size, flags=cv2.INTER_LINEAR)
    alpha = (cover.astype(np.float32) / 255.0)[..., None]
    roi = hi[y0:y1, x0:x1]
    roi[:] = roi * (1.0 - alpha) + warped[..., None].astype(np.float32) * alpha


def render(
    squares: list[tuple[np.ndarray, float, np.ndarray, np.ndarray]],
    seed: int = 0,
    blur_px: float = BLUR_PX,
    noise: float = NOISE,
) -> np.ndarray:
    """(H, W, 3) uint8 image of the given (texture, side m, R, t) squares over the background."""
    k = SUPERSAMPLE
    hi = cv2.resize(background(seed), (W * k, H * k), interpolation=cv2.INTER_LINEAR)
    hi = hi.astype(np.float32)
    for texture, side_m, R, t in squares:
        draw_square(hi, texture, side_m, R, t)
    lo = cv2.resize(hi, (W, H), interpolation=cv2.INTER_AREA)
    if blur_px > 0:
        lo = cv2.GaussianBlur(lo, (0, 0), blur_px)  # after the pixel integration: 16x cheaper
    lo = lo + np.random.default_rng(seed + 1).normal(0.0, noise, lo.shape)
    return np.clip(np.round(lo), 0, 255).astype(np.uint8)


def marker_square(
    marker_id: int, R: np.ndarray, t: np.ndarray, config: MarkerConfig = CONFIG
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """A lone printed marker with a one-cell white margin."""
    texture = face_texture(marker_id, margin_cells=1.0)
    side_m = config.marker_length_m * texture.shape[0] / (6 * CELL_PX)
    return texture, side_m, R, t


def cube_squares(
    cube: MarkerCube, R_obj: np.ndarray, t_obj: np.ndarray, marker_length_m: float | None = None
) -> list[tuple[np.ndarray, float, np.ndarray, np.ndarray]]:
    """Every face that looks towards the camera, as a white face with its marker centred.
    The marker is ``marker_length_m`` (default CONFIG's) wide on a face of
    cube.edge_length_m; (R_obj, t_obj) maps the cube's frame into the camera's."""
    length = CONFIG.marker_length_m if marker_length_m is None else marker_length_m
    squares = []
    for face, marker_id in cube.face_ids.items():
        R_of, t_of = cube.face_to_object(face)
        R_cf, t_cf = R_obj @ R_of, R_obj @ t_of + t_obj
        if np.dot(R_cf[:, 2], -t_cf) <= 0:  # face turned away from the camera
            continue
        margin_cells = 3.0 * (cube.edge_length_m / length - 1.0)
        texture = face_texture(marker_id, margin_cells)
        side_m = length * texture.shape[0] / (6 * CELL_PX)
        squares.append((texture, side_m, R_cf, t_cf))
    return squares
