"""civil-record on a real robot's protocol: civil-franka (started by civil-record itself)
driving a real franky-sim, the cameras video files (cv2.VideoWriter, MJPG) of a marker
cube rendered by tests/aruco_render.py at a known pose, markers from ArUco
(``--markers aruco --calibration FILE``), and the calibration file's checks.

The static camera's video shows the cube for 2 s, then 1 s of the empty scene, over and
over: an episode longer than 2.1 s holds frames of both, and the readings must be NaN
exactly on the empty ones.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from civil.dataset.aruco import MarkerCube, detect_markers
from civil.dataset.format import check
from civil.record.aruco_scene import ArucoAnnotator
from civil.record.calibration import load_calibration
from civil.record.cli import main
from civil.record.kinematics import flange_from_hand, flange_pose
from tests.aruco_render import K, background, cube_squares, render, rot

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}
FPS = 5
# Long enough for the start-up and one episode: on 2 cores busy with two trainings the
# grounding model took 54 s to load and civil-franka's first reset (franky-sim's start
# pose to home) 18 s.
VIDEO_S = 90
SHOWN, HIDDEN = 10, 5  # frames with the cube, frames without, in each 3 s
MARKER_M = 0.04
CUBE = MarkerCube("red block", {"+x": 0, "-x": 1, "+y": 2, "-y": 3, "+z": 4}, 0.05)
EGO = (96, 96, np.array([[80.0, 0.0, 47.5], [0.0, 80.0, 47.5], [0.0, 0.0, 1.0]]))
FLANGE_FROM_EGO = np.array(
    [[0.0, -1.0, 0.0, 0.05], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.03], [0.0, 0.0, 0.0, 1.0]]
)
# Measured on these frames (MJPG at OpenCV's default quality): 2.4 mm, 0.1 degrees.
POSITION_TOL_M = 0.005
ROTATION_TOL_DEG = 2.0


def look_at(eye: tuple, target: tuple) -> np.ndarray:
    """world_from_camera, OpenCV axes, the world's z up."""
    eye_v, target_v = np.asarray(eye, float), np.asarray(target, float)
    z = (target_v - eye_v) / np.linalg.norm(target_v - eye_v)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, eye_v
    return pose


WORLD_FROM_CAMERA = look_at((1.0, 0.0, 0.6), (0.5, 0.0, 0.0))
WORLD_FROM_CUBE = np.eye(4)
WORLD_FROM_CUBE[:3, :3] = rot(np.array([0.0, 0.0, 1.0]), math.radians(30.0))
WORLD_FROM_CUBE[:3, 3] = (0.55, 0.05, 0.025)  # on the table, upright
CAMERA_FROM_CUBE = np.linalg.inv(WORLD_FROM_CAMERA) @ WORLD_FROM_CUBE


def calibration_doc() -> dict:
    w, h, ego_k = EGO
    return {
        "format": 1,
        "markers": {"dictionary": "DICT_4X4_50", "marker_length_m": MARKER_M},
        "static": {
            "width": 640,
            "height": 480,
            "K": K.tolist(),
            "dist": [0, 0, 0, 0, 0],
            "world_from_camera": WORLD_FROM_CAMERA.tolist(),
        },
        "ego": {
            "width": w,
            "height": h,
            "K": ego_k.tolist(),
            "flange_from_camera": FLANGE_FROM_EGO.tolist(),
        },
        "objects": [
            {
                "name": CUBE.name,
                "category": "block",
                "rgba": [0.9, 0.1, 0.1, 1],
                "faces": dict(CUBE.face_ids),
                "edge_length_m": CUBE.edge_length_m,
            },
            {"name": "green block", "category": "block", "rgba": [0.1, 0.8, 0.2, 1]},
        ],
    }


def cube_frame() -> np.ndarray:
    squares = cube_squares(CUBE, CAMERA_FROM_CUBE[:3, :3], CAMERA_FROM_CUBE[:3, 3], MARKER_M)
    return render(squares, seed=3)


def write_video(path: Path, frames: list[np.ndarray], n: int) -> None:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    assert out.isOpened()
    for i in range(n):
        out.write(frames[i % len(frames)])
    out.release()


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("scene")
    calibration = d / "calibration.json"
    calibration.write_text(json.dumps(calibration_doc()))
    shown, empty = cube_frame(), render([], seed=3)
    write_video(d / "static.avi", [shown] * SHOWN + [empty] * HIDDEN, VIDEO_S * FPS)
    ego = cv2.resize(background(5), EGO[:2], interpolation=cv2.INTER_AREA)
    write_video(d / "ego.avi", [ego], VIDEO_S * FPS)
    return {"calibration": calibration, "static": d / "static.avi", "ego": d / "ego.avi"}


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(R_a.T @ R_b)[0])))


def _reading_errors(b: np.ndarray) -> tuple[float, float]:
    """(m, degrees) of one marker reading [x y z rx ry rz] from the cube's true pose."""
    R = cv2.Rodrigues(b[3:].astype(np.float64))[0]
    return (
        float(np.linalg.norm(b[:3] - CAMERA_FROM_CUBE[:3, 3])),
        _angle_deg(R, CAMERA_FROM_CUBE[:3, :3]),
    )


def _not_grounded(*_: object) -> tuple[str, ...]:
    raise AssertionError("frame() does not ground prompts")


def test_annotator_reads_the_cube_in_the_camera_frame_and_inpaints_it(scene: dict) -> None:
    """The readings mean what the simulator's do (annotate.marker_readings: the object's
    pose in the static camera's frame), the markers are gone from the image, the box holds
    the cube; the empty scene reads NaN."""
    calibration = load_calibration(scene["calibration"])
    annotator = ArucoAnnotator(calibration, _not_grounded)
    # The hand camera's mount goes into the data in the hand's frame, from the flange's.
    mount = np.asarray(annotator.meta("pick", 10.0).cameras["ego"].hand_from_camera)
    np.testing.assert_allclose(flange_from_hand() @ mount, calibration.ego.pose, atol=1e-12)
    rgb = np.ascontiguousarray(cube_frame()[..., ::-1])
    ego = cv2.resize(background(5), EGO[:2])
    q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    a = annotator.frame(rgb, ego, q, ("red block",))
    dist_m, angle_deg = _reading_errors(a.markers)
    assert dist_m < POSITION_TOL_M and angle_deg < ROTATION_TOL_DEG, (dist_m, angle_deg)
    assert detect_markers(a.static_image, K) == []
    assert annotator.box_order == ("green block", "red block")
    assert np.isnan(a.static_boxes[0]).all()  # no markers: no pose, no box
    x0, y0, x1, y1 = a.static_boxes[1]
    u, v, w = K @ CAMERA_FROM_CUBE[:3, 3]
    assert x0 < u / w < x1 and y0 < v / w < y1
    assert a.static_mask[int(v / w), int(u / w)] == 1 and a.static_mask.mean() < 0.05
    np.testing.assert_allclose(a.ego_pose, flange_pose(q) @ FLANGE_FROM_EGO, atol=1e-6)
    empty_rgb = np.ascontiguousarray(render([], seed=3)[..., ::-1])
    empty = annotator.frame(empty_rgb, ego, q, ())
    assert np.isnan(empty.markers).all() and not empty.static_mask.any()
    # The live view's markers while recording: the same position, NaN on the empty scene.
    live = annotator.static_markers(rgb)
    np.testing.assert_allclose(live[0], a.markers[:3], atol=1e-9)
    assert live.shape == (1, 3) and np.isnan(annotator.static_markers(empty_rgb)).all()


# Barrel distortion of a wide lens, OpenCV's (k1, k2, p1, p2, k3).
WIDE_LENS = np.array([-0.28, 0.09, 0.001, -0.0005, 0.0])


def distorted(rgb: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """What a camera with ``K`` and these distortion coefficients records of the ideal
    (pinhole) image ``rgb``: each recorded pixel samples the ideal image where its ray,
    undistorted, lands."""
    h, w = rgb.shape[:2]
    grid = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(grid.astype(np.float64), K, dist, P=K).reshape(h, w, 2)
    return cv2.remap(rgb, ideal[..., 0].astype(np.float32), ideal[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # fmt: skip


def test_a_distorting_lens_reads_the_cube_where_it_is_with_its_coefficients(
    tmp_path: Path,
) -> None:
    """The calibration's ``dist`` is what detection and pose use: the cube seen through a
    wide lens, toward the image's corner (about (509, 340) px of 640x480), reads at its
    true pose with the lens's coefficients (3.1 mm, 0.09 degrees measured) and far off
    without them (74 mm, 2.4 degrees)."""
    camera_from_cube = CAMERA_FROM_CUBE.copy()
    camera_from_cube[:2, 3] += (0.18, 0.10)
    squares = cube_squares(CUBE, camera_from_cube[:3, :3], camera_from_cube[:3, 3], MARKER_M)
    rgb = distorted(np.ascontiguousarray(render(squares, seed=3)[..., ::-1]), WIDE_LENS)
    doc = calibration_doc()
    errors = {}
    for name, dist in (("with", WIDE_LENS.tolist()), ("without", [0, 0, 0, 0, 0])):
        doc["static"]["dist"] = dist
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(doc))
        annotator = ArucoAnnotator(load_calibration(path), _not_grounded)
        b = annotator.frame(rgb, cv2.resize(background(5), EGO[:2]), np.zeros(7), ()).markers
        assert not np.isnan(b).any(), name
        R = cv2.Rodrigues(b[3:].astype(np.float64))[0]
        errors[name] = (
            float(np.linalg.norm(b[:3] - camera_from_cube[:3, 3])),
            _angle_deg(R, camera_from_cube[:3, :3]),
        )
    assert errors["with"][0] < POSITION_TOL_M and errors["with"][1] < ROTATION_TOL_DEG, errors
    assert errors["without"][0] > 5 * POSITION_TOL_M, errors


# ---------------------------------------------------------------- bad input


def _bad(doc: dict, path: list, value: object) -> dict:
    doc = json.loads(json.dumps(doc))
    target = doc
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return doc


_DELETE = object()
BAD_CALIBRATIONS = [
    (["format"], 2, "format must be 1"),
    (["static", "K"], [[600, 0, 320], [0, 600, 240]], "static.K must be 3 x 3"),
    (["static", "K"], [[-600, 0, 320], [0, 600, 240], [0, 0, 1]], "fx, fy > 0"),
    (
        ["static", "world_from_camera"],
        np.eye(4).tolist()[:3],
        "static.world_from_camera must be 4 x 4",
    ),
    (["static", "world_from_camera", 0, 0], 2.0, "rigid transform"),
    (["static", "dist"], [0, 0, 0], "static.dist"),
    (["static", "width"], 0, "static.width"),
    (["ego"], _DELETE, "ego must be a JSON object"),
    (["objects", 0, "faces"], {"-z": 1}, "face_ids keys"),
    (["objects", 0, "edge_length_m"], 0.03, "wider than the faces"),
    (["objects", 1, "name"], "red block", "names must differ"),
    (["objects", 1, "faces"], {"+x": 0}, "a marker id is on two faces"),
    (["markers", "dictionary"], "DICT_9X9_1", "dictionary"),
    (["static", "focal"], 600, "unknown field static.focal"),
]


def _record_args(out: Path, calibration: Path, *extra: str) -> list[str]:
    return [
        "--attach",
        "nobody",
        "--zenoh-endpoint",
        "tcp/127.0.0.1:1",  # never reached: refused before
        "--task",
        "pick",
        "--out",
        str(out),
        "--teleop",
        "none",
        "--calibration",
        str(calibration),
        "--prompt",
        "pick up the red block",
        *extra,
    ]


@pytest.mark.parametrize(("path", "value", "message"), BAD_CALIBRATIONS)
def test_a_bad_calibration_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture, path: list, value: object, message: str
) -> None:
    calibration = tmp_path / "bad.json"
    calibration.write_text(json.dumps(_bad(calibration_doc(), path, value)))
    out = tmp_path / "out.hdf5"
    assert main(_record_args(out, calibration)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and str(calibration) in err, err
    assert list(tmp_path.iterdir()) == [calibration]  # nothing written


def test_unreadable_calibrations_and_a_missing_camera_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "out.hdf5"
    for text, message in (("{", "not JSON"), ("[]", "one JSON object")):
        (tmp_path / "c.json").write_text(text)
        assert main(_record_args(out, tmp_path / "c.json")) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert main(_record_args(out, tmp_path / "none.json")) == 2
    assert "No such file" in capsys.readouterr().err
    good = tmp_path / "good.json"
    good.write_text(json.dumps(calibration_doc()))
    args = _record_args(out, good)
    args[:2] = ["--robot", "fr3", "--fci-ip", "127.0.0.1"]  # civil-franka: no cameras
    assert main([*args, "--camera", "static=clip.avi"]) == 2
    err = capsys.readouterr().err
    assert err == (
        "civil-record: civil-franka publishes no camera frames: give --camera ego=DEVICE|FILE\n"
    )
    assert main([*args, "--camera", "top=0", "--camera", "ego=0", "--camera", "static=0"]) == 2
    assert "--camera names static and ego" in capsys.readouterr().err
    r = subprocess.run(  # the same through the console script's interpreter
        [sys.executable, "-m", "civil.record.cli", *args],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--camera static" in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "good.json"]


# ---------------------------------------------------------------- franky-sim


@pytest.fixture(scope="module")
def franky_sim():
    pytest.importorskip("franky", reason="franky-control is not installed")
    pytest.importorskip("franky_sim", reason="franky-sim is not installed")
    from civil.franka.launch import start_franky_sim

    sim = start_franky_sim()
    yield sim
    sim.kill()


DOWN = [0.0, 0.0, -0.03, 0.0, 0.0, 0.0]
UP = [0.0, 0.0, 0.03, 0.0, 0.0, 0.0]


@pytest.mark.slow
@pytest.mark.realtime
def test_recording_from_civil_franka_with_video_cameras_and_aruco_markers(
    franky_sim, scene: dict, tmp_path: Path
) -> None:
    out = tmp_path / "real.hdf5"
    script = tmp_path / "s.jsonl"
    lines = [
        {"t": 0.2, "key": "start"},
        {"t": 0.3, "twist": DOWN, "gripper": 0},
        {"t": 1.8, "twist": UP, "gripper": 1},
        {"t": 3.6, "key": "save"},
        {"t": 3.9, "key": "quit"},
    ]
    script.write_text("".join(json.dumps(line) + "\n" for line in lines))
    cmd = [sys.executable, "-m", "civil.record.cli", "--robot", "frrec"]
    cmd += ["--fci-ip", franky_sim.host, "--realtime", "ignore", "--max-speed", "0.5"]
    cmd += ["--camera", f"static={scene['static']}", "--camera", f"ego={scene['ego']}"]
    cmd += ["--markers", "aruco", "--calibration", str(scene["calibration"])]
    cmd += ["--task", "pick", "--out", str(out), "--teleop", f"script:{script}", "--prompt", "ask"]
    rrd = tmp_path / "live.rrd"
    cmd += ["--rerun", f"save:{rrd}"]
    # A reset franky-sim did not finish within its bound (seen in CI rehearsals: a 2.70 s
    # move not done after 6 s of franky-sim's clock) is the driver refusing the scenario,
    # one line and no episode written, as it should; the recording is this test's subject, so
    # such a run is tried again, up to 3 times.
    for _ in range(3):
        t0 = time.monotonic()
        r = subprocess.run(
            cmd, input="pick up the red block\n", capture_output=True, text=True, env=ENV,
            timeout=120,
        )  # fmt: skip
        print(f"civil-record ran {time.monotonic() - t0:.1f} s")
        if r.returncode != 2 or "the reset motion" not in r.stderr:
            break
        if out.exists():  # the writer opened it before the reset: no episode in it
            with h5py.File(out) as f:
                assert len(f.get("data", {})) == 0
            out.unlink()
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    assert "prompt for this episode" in r.stdout and "saved demo_0" in r.stdout, r.stdout
    assert check(out) == []
    with h5py.File(out) as f:
        meta = json.loads(f["data"].attrs["cameras"])
        assert meta["static"]["world_from_camera"] == WORLD_FROM_CAMERA.tolist()
        assert json.loads(f["data"].attrs["marked"]) == ["red block"]
        g = f["data/demo_0"]
        assert json.loads(g.attrs["prompts"]) == ["pick up the red block"]
        assert "red block" in json.loads(g.attrs["relevant"])
        b = g["obs/markers"][()]
        images = g["obs/static_image"][()]
        q = g["obs/state"][:, :7].astype(float)
        ego_pose = g["obs/ego_pose"][()]
        masks = g["obs/static_mask"][()]
    seen = ~np.isnan(b[:, 0])
    assert len(b) >= 12 and seen.any() and not seen.all(), seen  # both phases of the video
    errors = np.array([_reading_errors(row) for row in b[seen]])
    print(
        f"{len(b)} frames, {seen.sum()} read: position error max {1e3 * errors[:, 0].max():.1f} mm, "
        f"rotation error max {errors[:, 1].max():.2f} degrees"
    )
    assert errors[:, 0].max() < POSITION_TOL_M and errors[:, 1].max() < ROTATION_TOL_DEG
    # NaN exactly where the video shows the empty scene: the (inpainted) cube's faces are
    # there on every frame read, and nowhere on the others.
    u, v, w = K @ CAMERA_FROM_CUBE[:3, 3]
    patch = (slice(int(v / w) - 8, int(v / w) + 8), slice(int(u / w) - 8, int(u / w) + 8))
    empty = np.ascontiguousarray(render([], seed=3)[..., ::-1])[patch].astype(int)
    shows_cube = np.array([np.abs(im[patch].astype(int) - empty).mean() > 15 for im in images])
    np.testing.assert_array_equal(shows_cube, seen)
    assert all(detect_markers(im, K) == [] for im in images)  # inpainted
    # The live view showed the cube where the static camera saw it, labelled "detected".
    from tests.runtime.test_telemetry import read_recording, row_values

    live = read_recording(rrd)["/world/static_camera/markers"]
    shown = row_values(live, "Points3D:positions", "Points3D:labels")
    assert len(shown) >= 1 and all(label == "detected" for _, label in shown), shown
    for position, _ in shown:
        assert np.linalg.norm(np.asarray(position) - CAMERA_FROM_CUBE[:3, 3]) < POSITION_TOL_M
    assert masks[seen].any(axis=(1, 2)).all() and not masks[~seen].any()
    np.testing.assert_allclose(ego_pose[0], flange_pose(q[0]) @ FLANGE_FROM_EGO, atol=1e-5)
    z = [flange_pose(qi)[2, 3] for qi in q]
    # The teleop moved the arm (franky-sim runs slower than the wall clock on a loaded
    # machine: 8 mm of the 45 mm commanded on 2 busy cores).
    assert max(z) - min(z) > 0.003, z
