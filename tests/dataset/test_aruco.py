"""ArUco detection, cube poses and inpainting on synthetic images of markers at known poses,
rendered by tests/aruco_render.py (a 640 x 480 camera, f = 600 px; blur 0.7 px, noise 2 grey
levels). Without blur and noise the black square's edges fall exactly on the projected
corners (test_renderer_is_exact).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from civil.dataset.aruco import (
    FACES,
    MarkerConfig,
    MarkerCube,
    MarkerDetection,
    MarkerError,
    Pose6D,
    average_rotations,
    cube_pose,
    detect_markers,
    inpaint_markers,
    marker_mask,
)
from tests.aruco_render import (
    H,
    K,
    W,
    background,
    cube_squares,
    marker_square,
    render,
    rot,
)

# Tolerances asserted for one 25 mm marker at 0.4-0.6 m, tilted 0-45 degrees (about 30 px
# wide in the image). Depth is the weakest direction: moving every corner 0.1 px inwards
# moves z by about 3 mm.
SINGLE_TRANSLATION_TOL_M = 0.005
SINGLE_ROTATION_TOL_DEG = 3.0
CUBE_TRANSLATION_TOL_M = 0.005
CUBE_ROTATION_TOL_DEG = 3.0


# --------------------------------------------------------------------------- rendering


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(R_a.T @ R_b)[0])))


def facing_pose(rng: np.random.Generator, max_tilt_deg: float = 45.0) -> tuple[np.ndarray, ...]:
    """A marker 0.4-0.6 m away inside the middle of the image, facing the camera, tilted by
    up to ``max_tilt_deg`` about a random in-plane axis and turned at random about its
    normal. Returns (R, t): marker -> camera."""
    z = rng.uniform(0.4, 0.6)
    u, v = rng.uniform(120, W - 120), rng.uniform(100, H - 100)
    t = z * np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    facing = np.diag([1.0, -1.0, -1.0])  # marker z towards the camera, marker y up in the image
    spin = rot(np.array([0.0, 0.0, 1.0]), rng.uniform(0, 2 * math.pi))
    phi = rng.uniform(0, 2 * math.pi)
    tilt = rot(
        np.array([math.cos(phi), math.sin(phi), 0.0]), math.radians(rng.uniform(0.0, max_tilt_deg))
    )
    return tilt @ facing @ spin, t


def test_renderer_is_exact() -> None:
    """A face-on 25 mm marker at 0.5 m spans x in [304.5, 334.5] px: 30 px, 5 px per bit."""
    image = render([marker_square(0, np.diag([1.0, -1.0, -1.0]), np.array([0, 0, 0.5]))], 0, 0, 0)
    row = image[227, :, 1].astype(int)  # through the top black border
    assert (row[305:335] < 3).all()  # black border
    assert (row[300:305] > 252).all() and (row[335:340] > 252).all()  # white margin
    assert (row[290:299] < 200).all() and (row[341:350] < 200).all()  # background


# --------------------------------------------------------------------------- configs


def test_config_defaults_and_corners() -> None:
    cfg = MarkerConfig()
    assert cfg.dictionary == "DICT_4X4_50"
    assert cfg.marker_length_m == 0.025
    c = cfg.marker_corners_m()
    assert c.shape == (4, 3)
    np.testing.assert_allclose(c[0], [-0.0125, 0.0125, 0.0])  # top-left, marker y up
    np.testing.assert_allclose(c[2], [0.0125, -0.0125, 0.0])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"dictionary": "DICT_9X9_1"}, "dictionary"),
        ({"dictionary": "CORNER_REFINE_NONE"}, "dictionary"),
        ({"marker_length_m": 0.0}, "marker_length_m"),
        ({"marker_length_m": float("nan")}, "marker_length_m"),
        ({"corner_refinement": "magic"}, "corner_refinement"),
    ],
)
def test_config_rejects_bad_fields(kwargs: dict, field: str) -> None:
    with pytest.raises(MarkerError, match=field):
        MarkerConfig(**kwargs)


def test_cube_face_transforms_follow_the_convention() -> None:
    cube = MarkerCube("block", {f: i for i, f in enumerate(FACES)}, edge_length_m=0.06)
    for face in FACES:
        R, t = cube.face_to_object(face)
        normal = np.zeros(3)
        normal["xyz".index(face[1])] = 1.0 if face[0] == "+" else -1.0
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[:, 2], normal)  # marker z = outward normal
        np.testing.assert_allclose(t, 0.03 * normal)  # centred on the face
        if face != "+z":
            np.testing.assert_allclose(R[:, 1], [0.0, 0.0, 1.0])  # marker up = object up
    assert cube.face_of(3) == FACES[3]
    assert cube.face_of(42) is None


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"name": "", "face_ids": {"+x": 1}}, "name"),
        ({"name": "b", "face_ids": {}}, "face_ids"),
        ({"name": "b", "face_ids": {"-z": 1}}, "face_ids"),
        ({"name": "b", "face_ids": {"+x": 1, "-x": 1}}, "face_ids"),
        ({"name": "b", "face_ids": {"+x": -1}}, "face_ids"),
        ({"name": "b", "face_ids": {"+x": 1}, "edge_length_m": -0.05}, "edge_length_m"),
    ],
)
def test_cube_rejects_bad_fields(kwargs: dict, field: str) -> None:
    with pytest.raises(MarkerError, match=field):
        MarkerCube(**kwargs)


def test_pose6d_vector_and_validation() -> None:
    pose = Pose6D(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(pose.as_vector(), [0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(pose.rotation_matrix() @ [1.0, 0.0, 0.0], [0, 1, 0], atol=1e-12)
    with pytest.raises(MarkerError, match="position"):
        Pose6D(np.zeros(2), np.zeros(3))


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class SingleMarkerErrors:
    translation_m: np.ndarray  # (N,)
    rotation_deg: np.ndarray  # (N,)
    corner_px: np.ndarray  # (N,) mean distance of the 4 corners to the true ones


def single_marker_errors(refinement: str, n: int = 40) -> SingleMarkerErrors:
    """Render n random poses (fixed seed) and measure the pose and corner errors; every
    marker must be found with its id."""
    config = MarkerConfig(corner_refinement=refinement)
    rng = np.random.default_rng(7)
    t_err, r_err, c_err = [], [], []
    for i in range(n):
        R, t = facing_pose(rng)
        marker_id = int(rng.integers(0, 50))
        image = render([marker_square(marker_id, R, t)], seed=i)
        detections = detect_markers(image, K, None, config)
        assert [d.marker_id for d in detections] == [marker_id], (refinement, i)
        det = detections[0]
        assert det.corners.shape == (4, 2)
        assert det.reprojection_error_px < 0.5
        true, _ = cv2.projectPoints(config.marker_corners_m(), cv2.Rodrigues(R)[0], t, K, None)
        t_err.append(np.linalg.norm(det.tvec - t))
        r_err.append(_angle_deg(cv2.Rodrigues(det.rvec)[0], R))
        c_err.append(np.linalg.norm(det.corners - true.reshape(4, 2), axis=1).mean())
    return SingleMarkerErrors(np.array(t_err), np.array(r_err), np.array(c_err))


def test_single_marker_pose_accuracy() -> None:
    """40 random poses (0.4-0.6 m, tilt up to 45 degrees): right ids, accurate poses."""
    errors = single_marker_errors("edges")
    assert errors.translation_m.max() < SINGLE_TRANSLATION_TOL_M
    assert errors.rotation_deg.max() < SINGLE_ROTATION_TOL_DEG
    # Means well below the bounds: a biased corner refinement (ArUco's subpix: ~8 mm, 3
    # degrees on average here) fails these.
    assert errors.translation_m.mean() < 0.001
    assert errors.rotation_deg.mean() < 0.5
    assert errors.corner_px.mean() < 0.05


def test_edge_refinement_beats_arucos_subpix() -> None:
    """What MarkerConfig's docstring claims: "edges" corners are far closer to the truth."""
    edges = single_marker_errors("edges", n=10)
    subpix = single_marker_errors("subpix", n=10)
    assert edges.corner_px.mean() < 0.25 * subpix.corner_px.mean()
    assert edges.translation_m.mean() < subpix.translation_m.mean()


def test_detection_ignores_channel_order_and_accepts_grey() -> None:
    R, t = facing_pose(np.random.default_rng(3))
    bgr = render([marker_square(5, R, t)])
    for image in (bgr, np.ascontiguousarray(bgr[..., ::-1]), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)):
        assert [d.marker_id for d in detect_markers(image, K)] == [5]


def test_several_markers_sorted_by_id_and_no_markers() -> None:
    R = np.diag([1.0, -1.0, -1.0])
    image = render(
        [
            marker_square(9, R, np.array([-0.12, 0.0, 0.5])),
            marker_square(2, R, np.array([0.12, 0.0, 0.5])),
        ]
    )
    detections = detect_markers(image, K)
    assert [d.marker_id for d in detections] == [2, 9]
    assert detections[0].tvec[0] > 0 > detections[1].tvec[0]
    assert detect_markers(background(), K) == []


def test_marker_of_another_dictionary_is_not_read() -> None:
    R = np.diag([1.0, -1.0, -1.0])
    image = render([marker_square(3, R, np.array([0.0, 0.0, 0.5]))])
    assert detect_markers(image, K, config=MarkerConfig(dictionary="DICT_6X6_250")) == []


# --------------------------------------------------------------------------- cubes


def test_cube_pose_is_exact_on_exact_detections() -> None:
    """Poses built from the truth give the truth back, for every face and every subset."""
    cube = MarkerCube("block", {f: 10 + i for i, f in enumerate(FACES)}, edge_length_m=0.04)
    R_obj = rot(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 1.1)
    t_obj = np.array([0.05, -0.02, 0.5])
    dets = []
    for face, marker_id in cube.face_ids.items():
        R_of, t_of = cube.face_to_object(face)
        R_cf, t_cf = R_obj @ R_of, R_obj @ t_of + t_obj
        dets.append(
            MarkerDetection(marker_id, np.zeros((4, 2)), cv2.Rodrigues(R_cf)[0].ravel(), t_cf, 0.0)
        )
    for subset in (dets[:1], dets[3:4], dets[1:3], dets):
        pose = cube_pose(subset, cube)
        assert pose is not None
        np.testing.assert_allclose(pose.position, t_obj, atol=1e-12)
        assert _angle_deg(pose.rotation_matrix(), R_obj) < 1e-6
    other = MarkerDetection(3, np.zeros((4, 2)), np.zeros(3), np.array([0, 0, 1.0]), 0.0)
    assert cube_pose([other], cube) is None
    assert cube_pose([], cube) is None


def test_rotation_average_is_the_midpoint() -> None:
    axis = np.array([1.0, 2.0, -1.0]) / math.sqrt(6.0)
    R0 = rot(np.array([0.0, 1.0, 0.0]), 0.7)
    mean = average_rotations([rot(axis, 0.1) @ R0, rot(axis, -0.1) @ R0])
    assert _angle_deg(mean, R0) < 1e-6
    with pytest.raises(MarkerError):
        average_rotations([])


def test_cube_with_two_visible_faces() -> None:
    """A 40 mm cube turned so that two of its side faces show, each seen up to about 65
    degrees off face on; the averaged pose is within tolerance, and its error is no larger
    than the single faces' mean error."""
    cube = MarkerCube("block", {"+x": 0, "-x": 1, "+y": 2, "-y": 3}, edge_length_m=0.04)
    rng = np.random.default_rng(11)
    avg_t, single_t, avg_r, single_r = [], [], [], []
    for n in range(12):
        # Object z up in the world = -y in the camera; the camera looks 30 degrees down.
        down = rot(np.array([1.0, 0.0, 0.0]), math.radians(30.0))
        yaw = rot(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(35, 55) + 90 * (n % 4)))
        R_obj = down @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ yaw
        t_obj = np.array(
            [rng.uniform(-0.06, 0.06), rng.uniform(-0.04, 0.04), rng.uniform(0.4, 0.6)]
        )
        image = render(cube_squares(cube, R_obj, t_obj), seed=n)
        detections = detect_markers(image, K)
        assert len(detections) == 2, (n, [d.marker_id for d in detections])
        assert max(d.tilt_deg() for d in detections) < 68.0
        pose = cube_pose(detections, cube)
        assert pose is not None
        t_err = np.linalg.norm(pose.position - t_obj)
        r_err = _angle_deg(pose.rotation_matrix(), R_obj)
        assert t_err < CUBE_TRANSLATION_TOL_M, n
        assert r_err < CUBE_ROTATION_TOL_DEG, n
        singles = [cube_pose([d], cube) for d in detections]
        s_t = [np.linalg.norm(p.position - t_obj) for p in singles]
        s_r = [_angle_deg(p.rotation_matrix(), R_obj) for p in singles]
        assert t_err <= np.mean(s_t) + 1e-9  # the mean's error never exceeds the mean error
        assert r_err <= max(s_r) + 1e-6  # the rotation midpoint lies between the two
        avg_t.append(t_err)
        single_t.extend(s_t)
        avg_r.append(r_err)
        single_r.extend(s_r)
    assert np.mean(avg_t) <= np.mean(single_t)
    assert np.mean(avg_r) <= np.mean(single_r)


def test_cube_pose_drops_steep_faces_on_request() -> None:
    cube = MarkerCube("block", {"+x": 0, "-y": 1}, edge_length_m=0.04)
    R_obj = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ rot(
        np.array([0.0, 0.0, 1.0]), math.radians(-20.0)
    )  # -y faces the camera 20 degrees off, +x is seen 70 degrees off
    t_obj = np.array([0.0, 0.0, 0.5])
    dets = []
    for face, marker_id in cube.face_ids.items():
        R_of, t_of = cube.face_to_object(face)
        R_cf, t_cf = R_obj @ R_of, R_obj @ t_of + t_obj
        if face == "+x":
            t_cf = t_cf + np.array([0.0, 0.0, 0.03])  # a steep face's typical depth error
        dets.append(
            MarkerDetection(marker_id, np.zeros((4, 2)), cv2.Rodrigues(R_cf)[0].ravel(), t_cf, 0.1)
        )
    steep, frontal = (d.tilt_deg() for d in dets)
    assert steep > 65.0 and frontal < 25.0
    assert np.linalg.norm(cube_pose(dets, cube).position - t_obj) > 0.01
    kept = cube_pose(dets, cube, max_tilt_deg=60.0)
    np.testing.assert_allclose(kept.position, t_obj, atol=1e-12)
    assert cube_pose(dets[:1], cube, max_tilt_deg=60.0) is None
    with pytest.raises(MarkerError, match="max_tilt_deg"):
        cube_pose(dets, cube, max_tilt_deg=120.0)


def test_cube_pose_rejects_by_reprojection_error() -> None:
    cube = MarkerCube("block", {"+x": 0})
    det = MarkerDetection(0, np.zeros((4, 2)), np.zeros(3), np.array([0, 0, 0.5]), 2.0)
    assert cube_pose([det], cube, max_reprojection_error_px=1.0) is None
    assert cube_pose([det], cube, max_reprojection_error_px=3.0) is not None
    with pytest.raises(MarkerError, match="max_reprojection_error_px"):
        cube_pose([det], cube, max_reprojection_error_px=0.0)


# --------------------------------------------------------------------------- inpainting


def test_inpainting_removes_markers_and_keeps_the_rest() -> None:
    R = np.diag([1.0, -1.0, -1.0])
    tilted = rot(np.array([0.0, 1.0, 0.0]), 0.5) @ R
    image = render(
        [
            marker_square(4, R, np.array([-0.1, 0.02, 0.45])),
            marker_square(17, tilted, np.array([0.1, -0.03, 0.55])),
        ]
    )
    before = image.copy()
    detections = detect_markers(image, K)
    assert [d.marker_id for d in detections] == [4, 17]
    out = inpaint_markers(image, detections, dilate_px=3)
    np.testing.assert_array_equal(image, before)  # the input is untouched
    assert out is not image and out.shape == image.shape and out.dtype == np.uint8
    assert detect_markers(out, K) == []
    # Pixels more than a few px outside the grown quadrilaterals keep their values exactly.
    far = cv2.dilate(marker_mask(image.shape, detections, dilate_px=3), np.ones((5, 5))) == 0
    np.testing.assert_array_equal(out[far], image[far])
    inside = marker_mask(image.shape, detections, dilate_px=0) > 0
    assert np.abs(out[inside].astype(int) - image[inside].astype(int)).mean() > 20
    # The white paper margin (one bit = 1/6 of the side) stays unless the mask covers it.
    around = marker_mask(image.shape, detections, 0, margin=0.25) > 0
    white_before = int((image[around].min(axis=1) > 230).sum())
    assert white_before > 300
    assert (out[around].min(axis=1) > 230).sum() > 0.3 * white_before
    clean = inpaint_markers(image, detections, dilate_px=2, margin=1 / 6)
    assert (clean[around].min(axis=1) > 230).sum() == 0
    assert detect_markers(clean, K) == []
    # Without detections the image comes back as a copy.
    same = inpaint_markers(image, [])
    assert same is not image
    np.testing.assert_array_equal(same, image)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((480, 640, 3), np.float32), "uint8"),
        (np.zeros((480, 640, 4), np.uint8), "shape"),
        (np.zeros((640,), np.uint8), "shape"),
        ([[0, 0], [0, 0]], "numpy"),
    ],
)
def test_bad_images_raise(image: object, match: str) -> None:
    with pytest.raises(MarkerError, match=match):
        detect_markers(image, K)  # type: ignore[arg-type]
    with pytest.raises(MarkerError, match=match):
        inpaint_markers(image, [])  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("K_bad", "dist", "match"),
    [
        (np.eye(2), None, "K"),
        (np.array([[0.0, 0, 320], [0, 600, 240], [0, 0, 1]]), None, "fx"),
        (np.array([[600.0, 0, 320], [0, 600, 240], [0, 1, 1]]), None, "last row"),
        (np.full((3, 3), np.nan), None, "finite"),
        (K, np.zeros(3), "dist_coeffs"),
        (K, np.array([0.0, 0.0, 0.0, 0.0, np.inf]), "dist_coeffs"),
    ],
)
def test_bad_cameras_raise(K_bad: np.ndarray, dist: np.ndarray | None, match: str) -> None:
    with pytest.raises(MarkerError, match=match):
        detect_markers(background(), K_bad, dist)


def test_bad_dilation_raises_and_errors_are_value_errors() -> None:
    with pytest.raises(MarkerError, match="dilate_px"):
        inpaint_markers(background(), [], dilate_px=-1)
    with pytest.raises(MarkerError, match="margin"):
        inpaint_markers(background(), [], margin=-0.1)
    with pytest.raises(ValueError):
        inpaint_markers(background(), [], radius_px=0.0)
    assert issubclass(MarkerError, ValueError)
