"""ArUco markers for real recordings, as in the CIVIL paper.

People stick ArUco markers on the objects that matter; the camera reads each marker's 6-D
pose; an object carrying markers on several faces (a ``MarkerCube``) gets one pose from all
faces it shows; afterwards the markers are inpainted out of the images, so that the policy
never learns to look for them.

Frames and conventions (OpenCV's):

- camera frame: x right, y down, z forward (along the optical axis), in m;
- marker frame: origin at the marker centre, x to the right of the printed marker, y up,
  z out of the printed side (towards whoever reads it). Corner order is ArUco's: top-left,
  top-right, bottom-right, bottom-left, i.e. (-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2),
  (-s/2, -s/2) for side length s;
- a pose (``rvec``, ``tvec``) maps points from the marker (or object) frame into the camera
  frame: ``p_cam = R(rvec) @ p + tvec``; ``rvec`` is a rotation vector in rad.

Shapes: N markers, H x W images, corners (N, 4, 2) in px with pixel centres at integers.

Only numpy and OpenCV (``cv2.aruco``, from opencv-contrib) are needed: no torch, no pybullet.
"""

from __future__ import annotations

import logging
import math
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

log = logging.getLogger(__name__)

FACES: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z")
# ArUco's own corner refinements, plus "edges" (this module's; see ``refine_corners``), which
# starts from ArUco's unrefined corners.
CORNER_REFINEMENTS: dict[str, int] = {
    "edges": cv2.aruco.CORNER_REFINE_NONE,
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}
_DIST_LENGTHS = (4, 5, 8, 12, 14)


class MarkerError(ValueError):
    """Bad input to the marker functions (image, camera matrix, config); one-line message."""


# --------------------------------------------------------------------------- configs, data


@dataclass(frozen=True)
class MarkerConfig:
    """Which markers are printed and how to find them.

    ``dictionary`` names one of OpenCV's predefined dictionaries (``cv2.aruco.DICT_*``);
    ``marker_length_m`` is the side of the black square (the printed marker without its white
    margin), in m; ``corner_refinement`` is one of ``CORNER_REFINEMENTS``.

    "edges" (the default) fits a line to each side of the marker's black square and
    intersects them. On synthetic 640 x 480 images of a 25 mm marker at 0.4-0.6 m (about
    30 px wide, 0.7 px blur) it put corners within 0.02 px on average against 0.4 px for
    ArUco's "subpix", which sits consistently inside the square and so overestimates the
    depth by 5-10 mm (see tests/dataset/test_aruco.py).
    """

    dictionary: str = "DICT_4X4_50"
    marker_length_m: float = 0.025
    corner_refinement: str = "edges"

    def __post_init__(self) -> None:
        if not (
            isinstance(self.dictionary, str)
            and self.dictionary.startswith("DICT_")
            and isinstance(getattr(cv2.aruco, self.dictionary, None), int)
        ):
            raise MarkerError(
                f"MarkerConfig.dictionary must name a cv2.aruco.DICT_* dictionary, "
                f"got {self.dictionary!r}"
            )
        if not (
            isinstance(self.marker_length_m, int | float)
            and not isinstance(self.marker_length_m, bool)
            and math.isfinite(self.marker_length_m)
            and self.marker_length_m > 0
        ):
            raise MarkerError(
                f"MarkerConfig.marker_length_m must be a positive number (m), "
                f"got {self.marker_length_m!r}"
            )
        if self.corner_refinement not in CORNER_REFINEMENTS:
            raise MarkerError(
                f"MarkerConfig.corner_refinement must be one of {tuple(CORNER_REFINEMENTS)}, "
                f"got {self.corner_refinement!r}"
            )

    def aruco_dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def marker_corners_m(self) -> np.ndarray:
        """The marker's corners in its own frame, ArUco order, (4, 3) in m."""
        h = self.marker_length_m / 2.0
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _cells_across(dictionary: cv2.aruco.Dictionary, params: cv2.aruco.DetectorParameters) -> int:
    """Bits across a marker, its black border included."""
    return int(dictionary.markerSize) + 2 * int(params.markerBorderBits)


def _rotation_matrix(rvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return R


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    rvec, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return rvec.reshape(3)


def _vector3(value: object, what: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise MarkerError(f"{what} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True, eq=False)
class Pose6D:
    """A rigid pose in the camera frame: ``position`` (3,) in m, ``rotvec`` (3,) a rotation
    vector in rad (axis times angle), mapping object coordinates into camera coordinates.
    Compared by identity; compare ``as_vector()`` for values."""

    position: np.ndarray
    rotvec: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vector3(self.position, "Pose6D.position"))
        object.__setattr__(self, "rotvec", _vector3(self.rotvec, "Pose6D.rotvec"))
        self.position.flags.writeable = False
        self.rotvec.flags.writeable = False

    def as_vector(self) -> np.ndarray:
        """[x, y, z, rx, ry, rz]: (6,) float64, m then rad."""
        return np.concatenate([self.position, self.rotvec])

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) rotation object -> camera."""
        return _rotation_matrix(self.rotvec)


@dataclass(frozen=True, eq=False)
class MarkerDetection:
    """One detected marker: its id, its corners (4, 2) in px (ArUco order), its pose in the
    camera frame (``rvec`` rad, ``tvec`` m) and the RMS corner reprojection error of that
    pose, in px."""

    marker_id: int
    corners: np.ndarray
    rvec: np.ndarray
    tvec: np.ndarray
    reprojection_error_px: float

    def pose(self) -> Pose6D:
        return Pose6D(self.tvec, self.rvec)

    def tilt_deg(self) -> float:
        """Angle between the marker's normal and its line of sight to the camera, in degrees
        (0: seen face on). Pose errors grow quickly beyond about 50 degrees."""
        normal = _rotation_matrix(self.rvec)[:, 2]
        to_camera = -np.asarray(self.tvec, dtype=np.float64)
        cos = float(np.dot(normal, to_camera) / max(float(np.linalg.norm(to_camera)), 1e-12))
        return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


@dataclass(frozen=True)
class MarkerCube:
    """An object that carries markers on some faces of a cube centred at its origin.

    ``face_ids`` maps a face (one of ``FACES``: "+x", "-x", "+y", "-y", "+z", in the object's
    frame) to the id of the marker stuck on it; ``edge_length_m`` is the cube's edge, in m.
    Each marker is centred on its face with its z axis along the face's outward normal. On the
    four side faces the marker's y axis (the printed marker's "up") points along the object's
    +z; on the +z face the marker's x and y axes are the object's x and y.
    """

    name: str
    face_ids: Mapping[str, int]
    edge_length_m: float = 0.05
    _by_id: Mapping[int, str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise MarkerError(f"MarkerCube.name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.face_ids, Mapping) or not self.face_ids:
            raise MarkerError(
                f"MarkerCube {self.name!r}: face_ids must map faces to marker ids, "
                f"got {self.face_ids!r}"
            )
        bad_faces = sorted(str(f) for f in self.face_ids if f not in FACES)
        if bad_faces:
            raise MarkerError(
                f"MarkerCube {self.name!r}: face_ids keys must be in {FACES}, got {bad_faces}"
            )
        ids = list(self.face_ids.values())
        if not all(isinstance(i, int | np.integer) and not isinstance(i, bool) for i in ids) or (
            min(ids) < 0
        ):
            raise MarkerError(
                f"MarkerCube {self.name!r}: face_ids values must be ids >= 0, got {ids}"
            )
        if len(set(ids)) != len(ids):
            raise MarkerError(f"MarkerCube {self.name!r}: face_ids values must differ, got {ids}")
        if not (
            isinstance(self.edge_length_m, int | float)
            and not isinstance(self.edge_length_m, bool)
            and math.isfinite(self.edge_length_m)
            and self.edge_length_m > 0
        ):
            raise MarkerError(
                f"MarkerCube {self.name!r}: edge_length_m must be a positive number (m), "
                f"got {self.edge_length_m!r}"
            )
        faces = {f: int(i) for f, i in self.face_ids.items()}
        object.__setattr__(self, "face_ids", types.MappingProxyType(faces))
        by_id = {i: f for f, i in faces.items()}
        object.__setattr__(self, "_by_id", types.MappingProxyType(by_id))

    def face_of(self, marker_id: int) -> str | None:
        """The face that carries ``marker_id``, or None if this cube does not carry it."""
        return self._by_id.get(int(marker_id))

    def face_to_object(self, face: str) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), t (3,) m) mapping marker-frame points on ``face`` into the object frame:
        ``p_obj = R @ p_marker + t``."""
        return _face_to_object(face, self.edge_length_m)


def _face_to_object(face: str, edge_length_m: float) -> tuple[np.ndarray, np.ndarray]:
    if face not in FACES:
        raise MarkerError(f"face must be one of {FACES}, got {face!r}")
    axis = {"x": 0, "y": 1, "z": 2}[face[1]]
    z = np.zeros(3)
    z[axis] = 1.0 if face[0] == "+" else -1.0
    y = np.array([0.0, 1.0, 0.0]) if face == "+z" else np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)  # columns: the marker's axes in the object frame
    return R, z * (edge_length_m / 2.0)


# --------------------------------------------------------------------------- input checks


def _check_image(image: np.ndarray) -> None:
    if not isinstance(image, np.ndarray):
        raise MarkerError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise MarkerError(f"image must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise MarkerError(f"image must be (H, W, 3) or (H, W), got shape {image.shape}")
    if image.shape[0] < 2 or image.shape[1] < 2:
        raise MarkerError(f"image must be at least 2 x 2 px, got shape {image.shape}")


def _check_camera(K: np.ndarray, dist_coeffs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise MarkerError(f"K must be a 3 x 3 camera matrix, got {K!r}") from None
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise MarkerError(f"K must be a finite 3 x 3 camera matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise MarkerError(f"K must have fx, fy > 0 and last row [0, 0, 1], got {K.tolist()}")
    if dist_coeffs is None:
        return K, np.zeros(5)
    try:
        dist = np.asarray(dist_coeffs, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise MarkerError(f"dist_coeffs must be numbers or None, got {dist_coeffs!r}") from None
    if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
        raise MarkerError(
            f"dist_coeffs must hold {_DIST_LENGTHS} finite numbers or be None, got {dist.size}"
        )
    return K, dist


# --------------------------------------------------------------------------- detection


def _gray(image: np.ndarray) -> np.ndarray:
    # The channel order (BGR or RGB) only changes the grey weights a little; markers are
    # black on white, so detection does not depend on it.
    if image.ndim == 2:
        return np.ascontiguousarray(image)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)


def detect_markers(
    image: np.ndarray,
    K: np.ndarray,
    dist_coeffs: np.ndarray | None = None,
    config: MarkerConfig | None = None,
) -> list[MarkerDetection]:
    """Find every marker of ``config.dictionary`` in ``image`` and estimate its pose.

    ``image`` is (H, W, 3) uint8, BGR or RGB (or (H, W) grey); ``K`` the (3, 3) camera matrix
    in px; ``dist_coeffs`` OpenCV's distortion coefficients or None for none. Each marker's
    pose comes from ``cv2.solvePnP`` with ``SOLVEPNP_IPPE_SQUARE``, taking the solution with
    the lower reprojection error. Detections are sorted by id.
    """
    config = config or MarkerConfig()
    _check_image(image)
    K, dist = _check_camera(K, dist_coeffs)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = CORNER_REFINEMENTS[config.corner_refinement]
    dictionary = config.aruco_dictionary()
    detector = cv2.aruco.ArucoDetector(dictionary, params)
    gray = _gray(image)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return []
    object_points = config.marker_corners_m()
    detections = []
    for quad, marker_id in zip(corners, ids.reshape(-1), strict=True):
        image_points = np.asarray(quad, dtype=np.float64).reshape(4, 2)
        if config.corner_refinement == "edges":
            image_points = refine_corners(gray, image_points, _cells_across(dictionary, params))
        ok, rvec, tvec = cv2.solvePnP(
            object_points, image_points, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
        if not ok:
            log.debug("marker %d: solvePnP found no pose; dropped", int(marker_id))
            continue
        projected, _ = cv2.projectPoints(object_points, rvec, tvec, K, dist)
        residual = projected.reshape(4, 2) - image_points
        error = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
        detections.append(
            MarkerDetection(
                marker_id=int(marker_id),
                corners=image_points,
                rvec=rvec.reshape(3),
                tvec=tvec.reshape(3),
                reprojection_error_px=error,
            )
        )
    detections.sort(key=lambda d: d.marker_id)
    return detections


def _bilinear(gray: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``gray`` (H, W) float32 sampled at float px coordinates ``x``, ``y`` (any same shape),
    which must lie inside the image."""
    x0 = np.minimum(np.floor(x).astype(np.intp), gray.shape[1] - 2)
    y0 = np.minimum(np.floor(y).astype(np.intp), gray.shape[0] - 2)
    fx, fy = x - x0, y - y0
    top = gray[y0, x0] * (1.0 - fx) + gray[y0, x0 + 1] * fx
    bottom = gray[y0 + 1, x0] * (1.0 - fx) + gray[y0 + 1, x0 + 1] * fx
    return top * (1.0 - fy) + bottom * fy


_MIN_HALF_CELL_PX = 1.0  # a side whose bits are under 2 px across keeps ArUco's line


def _fit_side(
    gray: np.ndarray, corners: np.ndarray, i: int, cells: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """The line along side i (corner i to corner i + 1) as (point (2,), unit direction (2,)),
    fitted to sub-pixel edge points; None where the side is too small, too faint or too close
    to the image border to measure."""
    p0, p1 = corners[i], corners[(i + 1) % 4]
    length = float(np.linalg.norm(p1 - p0))
    d = (p1 - p0) / max(length, 1e-9)
    n = np.array([d[1], -d[0]])
    if np.dot(n, (p0 + p1) / 2.0 - corners.mean(axis=0)) < 0:
        n = -n  # outward
    # One bit across this side: the black border inside the edge, the white margin outside.
    across = min(abs(np.dot(corners[(i + 2) % 4] - p1, n)), abs(np.dot(corners[i - 1] - p0, n)))
    half = 0.5 * across / cells
    along = length / cells
    if half < _MIN_HALF_CELL_PX or along < 2.0:
        return None
    s = np.linspace(along, length - along, max(5, int(length - 2.0 * along)))  # (S,)
    o = np.linspace(-half, half, int(2.0 * half / 0.2) + 2)  # (O,) px along the normal
    base = p0 + s[:, None] * d  # (S, 2)
    pts = base[:, None, :] + o[None, :, None] * n  # (S, O, 2)
    h, w = gray.shape
    if pts.min() < 0 or pts[..., 0].max() > w - 1 or pts[..., 1].max() > h - 1:
        return None
    profile = _bilinear(gray, pts[..., 0], pts[..., 1])  # (S, O)
    dark, bright = float(np.median(profile[:, 0])), float(np.median(profile[:, -1]))
    if bright - dark < 10.0:
        return None
    # The fraction of dark along each profile, integrated, is the distance to the edge.
    dark_fraction = (bright - profile) / (bright - dark)
    area = (o[1] - o[0]) * (dark_fraction[:, 1:] + dark_fraction[:, :-1]).sum(axis=1) / 2.0
    edge = base + (area - half)[:, None] * n  # (S, 2)
    mean = edge.mean(axis=0)
    _, _, vt = np.linalg.svd(edge - mean)
    return mean, vt[0]


def _refine_once(gray: np.ndarray, corners: np.ndarray, cells: int) -> np.ndarray | None:
    """One pass of ``refine_corners``; None where no side could be measured."""
    lines = [_fit_side(gray, corners, i, cells) for i in range(4)]
    if all(line is None for line in lines):
        return None
    for i, line in enumerate(lines):
        if line is None:  # keep the line through this side's current corners
            p0, p1 = corners[i], corners[(i + 1) % 4]
            lines[i] = (p0, (p1 - p0) / max(float(np.linalg.norm(p1 - p0)), 1e-9))
    refined = np.empty_like(corners)
    for i in range(4):
        (m1, d1), (m2, d2) = lines[i - 1], lines[i]
        a = np.stack([d1, -d2], axis=1)
        if abs(np.linalg.det(a)) < 1e-3:
            return None
        refined[i] = m1 + np.linalg.solve(a, m2 - m1)[0] * d1
    return refined


def refine_corners(
    gray: np.ndarray, corners: np.ndarray, cells: int, passes: int = 4
) -> np.ndarray:
    """Sub-pixel corners of a marker's black square, (4, 2) px, from approximate ones.

    Along each side, profiles across the edge (one bit wide: half in the black border, half
    in the white margin) give the edge's position as the integral of the fraction of dark,
    which is unbiased for a symmetrically blurred step; a line fitted through those points
    on every side, intersected with its neighbours', gives the corners. ``cells`` is the
    number of bits across the marker, border included (6 for a 4x4 dictionary). A side whose
    bits are under 2 px across (a steeply tilted marker), faint, or at the image border keeps
    the line through its given corners; ``corners`` come back unchanged where no side can be
    measured or a corner would move by more than a bit.
    """
    g = np.asarray(gray, dtype=np.float32)
    start = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    current = start
    for _ in range(passes):
        refined = _refine_once(g, current, cells)
        if refined is None:
            return start
        current = refined
    sides = np.linalg.norm(np.roll(start, -1, axis=0) - start, axis=1)
    if np.linalg.norm(current - start, axis=1).max() > sides.min() / cells:
        log.debug("corner refinement moved a corner by more than a bit; kept ArUco's")
        return start
    return current


# --------------------------------------------------------------------------- object poses


def average_rotations(rotations: Sequence[np.ndarray]) -> np.ndarray:
    """The chordal L2 mean of (3, 3) rotation matrices: the rotation nearest (Frobenius) to
    their sum, via SVD. Equal to the geodesic mean for two rotations, close to it otherwise."""
    if len(rotations) == 0:
        raise MarkerError("average_rotations needs at least one rotation")
    U, _, Vt = np.linalg.svd(np.sum(np.asarray(rotations, dtype=np.float64), axis=0))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    return U @ D @ Vt


def cube_pose(
    detections: Sequence[MarkerDetection],
    cube: MarkerCube,
    max_reprojection_error_px: float | None = None,
    max_tilt_deg: float | None = None,
) -> Pose6D | None:
    """The pose of ``cube``'s object in the camera frame, from every visible face.

    Each detection of one of the cube's markers implies an object pose (marker pose composed
    with the face -> object transform); translations are averaged, rotations averaged with
    ``average_rotations``. Detections with a reprojection error above
    ``max_reprojection_error_px`` or seen more obliquely than ``max_tilt_deg`` (see
    ``MarkerDetection.tilt_deg``; each bound only if given) are ignored: one steep face can
    be off by centimetres and spoil the average. None if no face is left.
    """
    if max_reprojection_error_px is not None and not max_reprojection_error_px > 0:
        raise MarkerError(
            f"max_reprojection_error_px must be > 0 or None, got {max_reprojection_error_px!r}"
        )
    if max_tilt_deg is not None and not 0 < max_tilt_deg <= 90:
        raise MarkerError(f"max_tilt_deg must lie in (0, 90] or be None, got {max_tilt_deg!r}")
    rotations: list[np.ndarray] = []
    translations: list[np.ndarray] = []
    for det in detections:
        face = cube.face_of(det.marker_id)
        if face is None:
            continue
        if (
            max_reprojection_error_px is not None
            and det.reprojection_error_px > max_reprojection_error_px
        ):
            log.debug("cube %s: marker %d rejected (reprojection)", cube.name, det.marker_id)
            continue
        if max_tilt_deg is not None and det.tilt_deg() > max_tilt_deg:
            log.debug("cube %s: marker %d rejected (tilt)", cube.name, det.marker_id)
            continue
        R_obj_face, t_obj_face = cube.face_to_object(face)
        R_cam_face = _rotation_matrix(det.rvec)
        R_cam_obj = R_cam_face @ R_obj_face.T
        rotations.append(R_cam_obj)
        translations.append(np.asarray(det.tvec, dtype=np.float64) - R_cam_obj @ t_obj_face)
    if not rotations:
        return None
    R = average_rotations(rotations)
    return Pose6D(np.mean(translations, axis=0), _rotation_vector(R))


# --------------------------------------------------------------------------- inpainting


_UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # ArUco order


def marker_mask(
    shape: tuple[int, ...],
    detections: Sequence[MarkerDetection],
    dilate_px: int = 3,
    margin: float = 0.0,
) -> np.ndarray:
    """(H, W) uint8 mask, 255 inside every detected marker's quadrilateral, 0 elsewhere.

    Each quadrilateral is first grown on the marker's plane by ``margin`` times its side on
    every side (1/6 covers the one-bit white margin of a 4x4 marker), then dilated by
    ``dilate_px`` px."""
    if not isinstance(dilate_px, int | np.integer) or isinstance(dilate_px, bool) or dilate_px < 0:
        raise MarkerError(f"dilate_px must be an integer >= 0, got {dilate_px!r}")
    if not (isinstance(margin, int | float) and 0.0 <= margin <= 1.0):
        raise MarkerError(f"margin must lie in [0, 1] (a fraction of the side), got {margin!r}")
    grown = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * margin
    mask = np.zeros(shape[:2], dtype=np.uint8)
    for det in detections:
        quad = np.asarray(det.corners, dtype=np.float64).reshape(4, 2)
        if margin > 0:
            plane_to_image = cv2.getPerspectiveTransform(
                _UNIT_SQUARE.astype(np.float32), quad.astype(np.float32)
            )
            square = (_UNIT_SQUARE + grown).reshape(-1, 1, 2)
            quad = cv2.perspectiveTransform(square, plane_to_image).reshape(4, 2)
        # Fixed-point polygon fill keeps sub-pixel corners (4 fractional bits).
        cv2.fillConvexPoly(mask, np.round(quad * 16).astype(np.int32), 255, cv2.LINE_8, 4)
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1,) * 2)
        mask = cv2.dilate(mask, kernel)
    return mask


def inpaint_markers(
    image: np.ndarray,
    detections: Sequence[MarkerDetection],
    dilate_px: int = 3,
    radius_px: float = 3.0,
    margin: float = 0.0,
) -> np.ndarray:
    """A copy of ``image`` with every detected marker painted over (``cv2.inpaint``, Telea).

    The mask is ``marker_mask(image.shape, detections, dilate_px, margin)``; ``radius_px`` is
    the neighbourhood Telea draws from. Pixels outside the mask are unchanged; ``image`` itself
    is never modified. The detected corners are those of the black square: with the default
    ``margin=0`` the printed white margin around it stays in the image as a white patch; pass
    ``margin`` = the margin's width over the marker's side (1/6 for a one-bit margin on a 4x4
    marker) to paint it over too.
    """
    _check_image(image)
    if not (isinstance(radius_px, int | float) and math.isfinite(radius_px) and radius_px > 0):
        raise MarkerError(f"radius_px must be a positive number, got {radius_px!r}")
    mask = marker_mask(image.shape, detections, dilate_px, margin)
    if not mask.any():
        return image.copy()
    return cv2.inpaint(np.ascontiguousarray(image), mask, float(radius_px), cv2.INPAINT_TELEA)
