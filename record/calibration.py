"""The calibration file of a real scene for ``civil-record --markers aruco``: the cameras'
intrinsics and poses, and the marker cubes stuck on the objects (docs/real-robot.md, "Recording demonstrations").

A small JSON file, format 1::

    {
      "format": 1,
      "markers": {"dictionary": "DICT_4X4_50", "marker_length_m": 0.04},
      "static": {"width": 640, "height": 480,
                 "K": [[600, 0, 319.5], [0, 600, 239.5], [0, 0, 1]],
                 "dist": [0, 0, 0, 0, 0],
                 "world_from_camera": [[...4 numbers...], ..., [0, 0, 0, 1]]},
      "ego":    {"width": 96, "height": 96, "K": [[...], [...], [0, 0, 1]],
                 "flange_from_camera": [[...], ..., [0, 0, 0, 1]]},
      "objects": [
        {"name": "red block", "category": "block", "rgba": [0.9, 0.1, 0.1, 1],
         "faces": {"+x": 0, "-x": 1, "+y": 2, "-y": 3, "+z": 4}, "edge_length_m": 0.05},
        {"name": "green block", "category": "block", "rgba": [0.1, 0.8, 0.2, 1]}
      ]
    }

- ``markers``: OpenCV's ArUco dictionary and the side of each printed black square (m).
- ``static``: the fixed camera: its image size (px; the frames must have it), ``K`` (px),
  OpenCV's distortion coefficients ``dist`` (optional, 4, 5, 8, 12 or 14 numbers), and
  ``world_from_camera``, the camera's pose in the robot's base frame (m; OpenCV camera
  axes: x right, y down, z forward), a rigid 4x4 transform.
- ``ego``: the hand camera: size, ``K``, optional ``dist``, and ``flange_from_camera``,
  its pose in the Franka's flange frame (the hand-eye calibration).
- ``objects``: what the prompts may name (``category`` and ``rgba`` as the language
  grounding reads them; default ``"block"`` and grey). An object with ``faces`` is a
  marker cube (``civil.dataset.aruco.MarkerCube``: face -> marker id, ``edge_length_m``
  the cube's edge, default 0.05): the cube's frame is its centre, its z axis out of the
  ``+z`` face, which is the object frame the simulator's marker readings use for an
  upright block. The marker cubes, in file order, are the dataset's marked objects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from civil.dataset.aruco import FACES, MarkerConfig, MarkerCube, MarkerError

FORMAT = 1
_DIST_LENGTHS = (4, 5, 8, 12, 14)
ORTHONORMAL_TOL = 1e-3  # how far a typed-in rotation may be from a rotation


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message is one line naming the field."""


@dataclass(frozen=True)
class CameraCalibration:
    width: int  # px
    height: int  # px
    K: np.ndarray  # (3, 3) px
    dist: np.ndarray | None  # OpenCV's distortion coefficients, None for none
    pose: np.ndarray  # (4, 4): world_from_camera (static) or flange_from_camera (ego)


@dataclass(frozen=True)
class SceneObject:
    name: str
    category: str
    rgba: tuple[float, float, float, float]
    cube: MarkerCube | None  # None: an object without markers (no pose, no box)


@dataclass(frozen=True)
class Calibration:
    markers: MarkerConfig
    static: CameraCalibration
    ego: CameraCalibration
    objects: tuple[SceneObject, ...]

    @property
    def cubes(self) -> tuple[MarkerCube, ...]:
        return tuple(o.cube for o in self.objects if o.cube is not None)


def load_calibration(path: Path) -> Calibration:
    """Read and check a calibration file; :class:`CalibrationError` with one line
    (``FILE: field: what is wrong``) for anything unusable."""
    where = str(path)
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise CalibrationError(f"{where}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{where}: not a UTF-8 text file") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{where}: not JSON ({exc.msg}, line {exc.lineno})") from None
    try:
        return _parse(doc)
    except (CalibrationError, MarkerError) as exc:
        raise CalibrationError(f"{where}: {exc}") from None


def _parse(doc: object) -> Calibration:
    if not isinstance(doc, dict):
        raise CalibrationError("the file must hold one JSON object")
    if doc.get("format") != FORMAT:
        raise CalibrationError(f"format must be {FORMAT}, got {doc.get('format')!r}")
    _known(doc, "", ("format", "markers", "static", "ego", "objects"))
    m = _object(doc, "markers")
    _known(m, "markers.", ("dictionary", "marker_length_m"))
    markers = MarkerConfig(
        dictionary=m.get("dictionary", "DICT_4X4_50"),
        marker_length_m=m.get("marker_length_m", MarkerConfig.marker_length_m),
    )
    static = _camera(_object(doc, "static"), "static", "world_from_camera")
    ego = _camera(_object(doc, "ego"), "ego", "flange_from_camera")
    items = doc.get("objects")
    if not isinstance(items, list) or not items:
        raise CalibrationError("objects must be a non-empty list")
    objects = tuple(_scene_object(o, i) for i, o in enumerate(items))
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise CalibrationError(f"objects: names must differ, got {names}")
    if not any(o.cube is not None for o in objects):
        raise CalibrationError("objects: none carries markers (faces)")
    ids = [i for o in objects if o.cube is not None for i in o.cube.face_ids.values()]
    if len(set(ids)) != len(ids):
        raise CalibrationError(f"objects: a marker id is on two faces, got ids {sorted(ids)}")
    for o in objects:
        if o.cube is not None and markers.marker_length_m > o.cube.edge_length_m:
            raise CalibrationError(
                f"markers.marker_length_m ({markers.marker_length_m} m) is wider than "
                f"the faces of {o.name!r} (edge_length_m {o.cube.edge_length_m} m)"
            )
    return Calibration(markers, static, ego, objects)


def _known(doc: dict, prefix: str, fields: tuple[str, ...]) -> None:
    unknown = sorted(set(doc) - set(fields))
    if unknown:
        raise CalibrationError(f"unknown field {prefix}{unknown[0]} (known: {', '.join(fields)})")


def _object(doc: dict, name: str) -> dict:
    value = doc.get(name)
    if not isinstance(value, dict):
        raise CalibrationError(f"{name} must be a JSON object, got {_short(value)}")
    return value


def _short(value: object) -> str:
    return "nothing" if value is None else f"{json.dumps(value)[:40]}"


def _matrix(value: object, shape: tuple[int, int], what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise CalibrationError(
            f"{what} must be {shape[0]} x {shape[1]} finite numbers, got {_short(value)}"
        )
    return arr


def _camera(doc: dict, name: str, pose_field: str) -> CameraCalibration:
    _known(doc, f"{name}.", ("width", "height", "K", "dist", pose_field))
    size = []
    for field in ("width", "height"):
        v = doc.get(field)
        if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= 10000:
            raise CalibrationError(f"{name}.{field} must be a whole number of px, got {_short(v)}")
        size.append(v)
    K = _matrix(doc.get("K"), (3, 3), f"{name}.K")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise CalibrationError(f"{name}.K must have fx, fy > 0 and last row [0, 0, 1]")
    dist = None
    if doc.get("dist") is not None:
        try:
            dist = np.asarray(doc["dist"], dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            dist = np.zeros(0)
        if dist.size not in _DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise CalibrationError(
                f"{name}.dist must be {', '.join(map(str, _DIST_LENGTHS))} finite numbers, "
                f"got {_short(doc['dist'])}"
            )
    pose = _matrix(doc.get(pose_field), (4, 4), f"{name}.{pose_field}")
    R = pose[:3, :3]
    if (
        not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0])
        or np.abs(R.T @ R - np.eye(3)).max() > ORTHONORMAL_TOL
        or np.linalg.det(R) < 0
    ):
        raise CalibrationError(
            f"{name}.{pose_field} must be a rigid transform (a rotation, a translation in m, "
            "last row [0, 0, 0, 1])"
        )
    return CameraCalibration(size[0], size[1], K, dist, pose)


def _scene_object(doc: object, i: int) -> SceneObject:
    where = f"objects[{i}]"
    if not isinstance(doc, dict):
        raise CalibrationError(f"{where} must be a JSON object, got {_short(doc)}")
    _known(doc, f"{where}.", ("name", "category", "rgba", "faces", "edge_length_m"))
    name = doc.get("name")
    if not isinstance(name, str) or not name.strip():
        raise CalibrationError(f"{where}.name must be a non-empty string, got {_short(name)}")
    category = doc.get("category", "block")
    if not isinstance(category, str) or not category.strip():
        raise CalibrationError(f"{where}.category must be a non-empty string")
    rgba = doc.get("rgba", [0.5, 0.5, 0.5, 1.0])
    if (
        not isinstance(rgba, list)
        or len(rgba) != 4
        or not all(
            isinstance(c, int | float) and not isinstance(c, bool) and 0.0 <= c <= 1.0 for c in rgba
        )
    ):
        raise CalibrationError(f"{where}.rgba must be 4 numbers in [0, 1], got {_short(rgba)}")
    cube = None
    if "faces" in doc:
        faces = doc["faces"]
        if not isinstance(faces, dict) or not faces:
            raise CalibrationError(
                f"{where}.faces must map faces ({', '.join(FACES)}) to marker ids"
            )
        edge = doc.get("edge_length_m", 0.05)
        cube = MarkerCube(name, faces, edge_length_m=edge)
    elif "edge_length_m" in doc:
        raise CalibrationError(f"{where}.edge_length_m without faces: the object has no markers")
    return SceneObject(name, category, (*map(float, rgba),), cube)  # type: ignore[arg-type]
