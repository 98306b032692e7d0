"""What a saved Rerun recording holds, read back with the SDK's own reader: the Franka's
meshes as assets, both cameras and the markers in the robot's frame tree, the scene's
objects per episode, each in a frame of its own that the simulator's poses move, the episode
timelines and the events; JPEG images unless asked for raw; a close that never waits long
on a viewer that is not there. No simulator drives these
(test_run.py records a real episode)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from civil.runtime.protocol import ObjectPose, SceneState
from civil.runtime.telemetry import (
    BASE_FRAME,
    EPISODE,
    EPISODE_TICK,
    HAND_CAMERA_FRAME,
    HAND_FRAME,
    HAND_FROM_EGO_CAMERA,
    HAND_IMAGE_FRAME,
    STATIC_CAMERA_FRAME,
    EpisodeReset,
    Event,
    SceneObject,
    ScenePoses,
    Telemetry,
    TelemetryError,
    TelemetrySettings,
    Tick,
    finger_position,
    franka_urdf,
    scene_objects,
    spawn_viewer,
)

rerun = pytest.importorskip("rerun")
rerun_cli = pytest.importorskip("rerun_cli")
pytest.importorskip("pybullet_data", reason="the Franka's URDF comes from pybullet_data")


def read_recording(rrd: Path) -> dict[str, dict]:
    """entity path -> {"columns": set of column names, "timelines": set, "rows": [record batches]}"""
    from rerun.chunk import RrdReader

    out: dict[str, dict] = {}
    for chunk in RrdReader(rrd).stream():
        e = out.setdefault(chunk.entity_path, {"columns": set(), "timelines": set(), "rows": []})
        batch = chunk.to_record_batch()
        e["columns"].update(batch.schema.names)
        e["timelines"].update(chunk.timeline_names)
        e["rows"].append(batch)
    return out


def column_values(entity: dict, column: str) -> list:
    return [
        v
        for batch in entity["rows"]
        if column in batch.schema.names
        for v in batch.column(column).to_pylist()
    ]


def row_values(entity: dict, *columns: str) -> list[tuple]:
    """(column 1, column 2, ...) per logged row that holds all of ``columns``, each
    component's batch of one unwrapped, durations (the time timeline) in s, sorted by the
    first column."""
    import pyarrow as pa

    def values(column: pa.Array) -> list:
        if pa.types.is_duration(column.type):  # ns do not fit datetime.timedelta
            return [None if v is None else v / 1e9 for v in column.cast(pa.int64()).to_pylist()]
        return column.to_pylist()

    out = []
    for batch in entity["rows"]:
        if not set(columns) <= set(batch.schema.names):
            continue
        for row in zip(*(values(batch.column(c)) for c in columns), strict=True):
            if all(v is not None for v in row):
                out.append(tuple(v[0] if isinstance(v, list) and len(v) == 1 else v for v in row))
    return sorted(out, key=lambda r: r[0])


def assert_robot_tree(rec: dict[str, dict]) -> None:
    """The robot's meshes are present as assets, every link's visual geometry, and the
    static camera and the markers are attached to the robot's frames."""
    visuals = [
        p for p, e in rec.items() if "/visual_geometries/" in p and "Asset3D:blob" in e["columns"]
    ]
    links = {p.split("/visual_geometries/")[1].split("/")[0] for p in visuals}
    assert {f"panda_link{i}" for i in range(8)} | {"panda_hand"} <= links, sorted(rec)
    cam = rec["/world/static_camera"]
    assert BASE_FRAME in str(column_values(cam, "Transform3D:parent_frame"))
    assert STATIC_CAMERA_FRAME in str(column_values(cam, "Transform3D:child_frame"))
    pinhole = rec["/world/static_camera/image"]
    assert STATIC_CAMERA_FRAME in str(column_values(pinhole, "Pinhole:parent_frame"))
    assert "CoordinateFrame:frame" in pinhole["columns"]
    hand = rec["/world/hand_camera"]
    assert HAND_FRAME in str(column_values(hand, "Transform3D:parent_frame"))
    assert HAND_CAMERA_FRAME in str(column_values(hand, "Transform3D:child_frame"))
    hand_pinhole = rec["/world/hand_camera/image"]
    assert HAND_CAMERA_FRAME in str(column_values(hand_pinhole, "Pinhole:parent_frame"))
    assert HAND_IMAGE_FRAME in str(column_values(hand_pinhole, "CoordinateFrame:frame"))
    markers = rec["/world/static_camera/markers"]
    assert STATIC_CAMERA_FRAME in str(column_values(markers, "CoordinateFrame:frame"))
    assert BASE_FRAME in str(column_values(rec["/world"], "CoordinateFrame:frame"))


def test_a_saved_recording_holds_the_robot_s_meshes_and_one_frame_tree(tmp_path: Path) -> None:
    assert franka_urdf() is not None
    rrd = tmp_path / "t.rrd"
    K = np.array([[180.0, 0, 100], [0, 180.0, 100], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0.0, 0.8]
    ego_K = np.array([[54.7, 0, 42], [0, 54.7, 42], [0, 0, 1]])
    tel = Telemetry(TelemetrySettings(mode="save", path=rrd), K, pose, ego_K=ego_K)
    scenes = {
        7: [
            SceneObject("red block", "box", (0.05, 0.05, 0.05), (0.6, -0.2, 0.025), 0.3),
            SceneObject("red ball", "sphere", (0.05, 0.05, 0.05), (0.5, 0.0, 0.025)),
        ],
        8: [SceneObject("lamp post", "cylinder", (0.02, 0.02, 0.16), (0.27, 0.29, 0.08))],
    }
    for episode in (7, 8):
        tel.put(EpisodeReset(0.0, episode, scenes[episode], marked=("red block",)))
        tel.put(Event(0.0, f"episode {episode} start", episode=episode))
        for tick in range(3):
            tel.put(
                Tick(
                    time=0.1 * tick,
                    tick=tick,
                    q=np.zeros(7),
                    gripper_width=0.04,
                    target=np.zeros(7),
                    commanded=np.zeros(7),
                    gripper_command=1.0,
                    markers_cam=np.array([[0.0, 0.0, 0.9]]),
                    static_image=np.zeros((200, 200, 3), np.uint8) if tick == 0 else None,
                    ego_image=np.zeros((84, 84, 3), np.uint8) if tick == 0 else None,
                    episode_tick=tick + 1,
                )
            )
        tel.put(Event(0.3, f"episode {episode} success", episode=episode, success=True))
    tel.put(Event(0.4, "run completed"))
    tel.close()
    assert tel.dropped == 0
    rec = read_recording(rrd)
    assert_robot_tree(rec)
    q = rec["/robot/q"]
    assert EPISODE in q["timelines"] and {7, 8} <= set(column_values(q, EPISODE))
    # Every tick moves the arm's seven joints and the two fingers, on the run's timelines.
    tf = rec["/world/robot/transforms"]
    children = [c for row in column_values(tf, "Transform3D:child_frame") for c in row]
    assert len(children) == 6 * 9, len(children)
    assert set(children) == {f"panda_link{i}" for i in range(1, 8)} | {
        "panda_leftfinger",
        "panda_rightfinger",
    }
    assert {EPISODE, EPISODE_TICK, "tick", "time"} <= tf["timelines"]
    assert sorted(set(column_values(tf, EPISODE))) == [7, 8]
    # One entity per plot, a series per joint: one call a tick logs all seven.
    for path, prefix in (
        ("/robot/q", ""),
        ("/robot/dq/target", "target "),
        ("/robot/dq/smoothed", "smoothed "),
    ):
        rows = column_values(rec[path], "Scalars:scalars")
        assert len(rows) == 6 and all(len(r) == 7 for r in rows), (path, rows)
        names = column_values(rec[path], "SeriesLines:names")
        assert names == [[f"{prefix}j{i}" for i in range(1, 8)]], names
    texts = str(column_values(rec["/events"], "TextLog:text"))
    assert "episode 7 success" in texts and "run completed" in texts
    assert "Points3D:positions" in rec["/world/static_camera/markers"]["columns"]
    # The tick within the episode starts again at each reset.
    assert EPISODE_TICK in q["timelines"]
    assert column_values(q, EPISODE_TICK) == [1, 2, 3, 1, 2, 3]
    # Both cameras' images, JPEG by default, the hand camera's under the hand.
    for path in ("/world/static_camera/image", "/world/hand_camera/image"):
        assert "EncodedImage:blob" in rec[path]["columns"], rec[path]["columns"]
        assert "Image:buffer" not in rec[path]["columns"]
    # The scene's objects, each in a frame of its own that hangs from the base frame,
    # each episode's replacing the last's.
    block = rec["/world/scene/red_block"]
    assert "Boxes3D:half_sizes" in block["columns"]
    assert row_values(block, EPISODE, "CoordinateFrame:frame") == [(7, "scene_red_block")]
    ((_, parent, translation, quaternion),) = row_values(
        block,
        EPISODE,
        "Transform3D:parent_frame",
        "Transform3D:translation",
        "Transform3D:quaternion",
    )
    assert parent == BASE_FRAME
    np.testing.assert_allclose(translation, [0.6, -0.2, 0.025], atol=1e-6)
    # yaw 0.3 rad about z, as quaternion x y z w
    np.testing.assert_allclose(quaternion, [0, 0, np.sin(0.15), np.cos(0.15)], atol=1e-6)
    assert [e for e, _ in row_values(block, EPISODE, "Clear:is_recursive")] == [8]
    assert "Ellipsoids3D:half_sizes" in rec["/world/scene/red_ball"]["columns"]
    assert set(column_values(rec["/world/scene/lamp_post"], EPISODE)) == {8}
    assert "Cylinders3D:lengths" in rec["/world/scene/lamp_post"]["columns"]
    true = rec["/world/scene/red_block/true_marker"]
    assert row_values(true, EPISODE, "Points3D:positions", "Points3D:labels") == [
        (7, [0.0, 0.0, 0.0], "red block (true)")  # at the block's origin
    ]
    assert row_values(true, EPISODE, "CoordinateFrame:frame") == [(7, "scene_red_block")]
    assert [e for e, _ in row_values(true, EPISODE, "Clear:is_recursive")] == [8]
    assert "/world/scene/lamp_post/true_marker" not in rec  # the lamp post is not marked
    assert_scene_frames_hang_from_the_base(rec)


def assert_scene_frames_hang_from_the_base(rec: dict[str, dict]) -> None:
    """Every frame an entity under /world/scene lives in is the child of a transform from
    the base frame, logged on the object's entity: one transform tree for the 3D view."""
    children: dict[str, str] = {}
    parents: set[str] = set()
    scene = {p: e for p, e in rec.items() if p.startswith("/world/scene/")}
    for path, e in scene.items():
        for _, child, parent in row_values(
            e, "rerun.controls.RowId", "Transform3D:child_frame", "Transform3D:parent_frame"
        ):
            assert children.setdefault(child, path) == path, (child, path)
            parents.add(parent)
    assert parents == {BASE_FRAME}
    frames = {
        (path, frame)
        for path, e in scene.items()
        for _, frame in row_values(e, "rerun.controls.RowId", "CoordinateFrame:frame")
    }
    assert frames and all(frame in children for _, frame in frames), (frames, children)


def test_scene_poses_move_the_objects_and_their_true_markers(tmp_path: Path) -> None:
    """SCENE_STATE poses move the reset's objects by their frames' transforms (the shape
    and the true marker stay at the frame's origin); an object that did not move is not
    logged again; poses of another episode and of objects the reset did not name are not
    drawn."""
    rrd = tmp_path / "scene.rrd"
    tel = Telemetry(TelemetrySettings(mode="save", path=rrd), None, None)
    objects = [
        SceneObject("red block", "box", (0.05, 0.05, 0.05), (0.5, 0.1, 0.025)),
        SceneObject("blue block", "box", (0.05, 0.05, 0.05), (0.4, -0.1, 0.025)),
    ]
    tel.put(EpisodeReset(1.0, 3, objects, marked=("red block",)))
    tilt = (0.0, np.sin(0.2), 0.0, np.cos(0.2))  # 0.4 rad about y
    heights = (0.0252, 0.06, 0.12, 0.2)  # the first: settled by 0.2 mm, turned
    for i, z in enumerate(heights):
        poses = [
            ObjectPose("red block", (0.5, 0.1, z), tilt),
            ObjectPose("blue block", (0.4, -0.1, 0.025 + 1e-4 * i), (0.0, 0.0, 0.0, 1.0)),
        ]
        tel.put(ScenePoses(1.1 + 0.1 * i, SceneState(i, 0.5 + 0.1 * i, 3, tuple(poses))))
    stale = (ObjectPose("red block", (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)),)
    tel.put(ScenePoses(1.6, SceneState(9, 1.0, 2, stale)))  # the last episode's
    unknown = (ObjectPose("ghost", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),)
    tel.put(ScenePoses(1.7, SceneState(10, 1.1, 3, unknown)))  # not in the reset's scene
    tel.close()
    assert tel.dropped == 0 and tel.scene_poses_ignored == 2
    rec = read_recording(rrd)
    block = rec["/world/scene/red_block"]
    rows = row_values(
        block,
        "time",
        "Transform3D:translation",
        "Transform3D:quaternion",
        "Transform3D:child_frame",
    )
    # The reset's pose, then the four the simulator sent, in time; none from the stale one.
    assert [t for t, *_ in rows] == pytest.approx([1.0, 1.1, 1.2, 1.3, 1.4])
    np.testing.assert_allclose([p[2] for _, p, _, _ in rows], (0.025, *heights), atol=1e-6)
    np.testing.assert_allclose([p[:2] for _, p, _, _ in rows], [(0.5, 0.1)] * 5, atol=1e-6)
    np.testing.assert_allclose(rows[-1][2], tilt, atol=1e-6)
    assert {child for *_, child in rows} == {"scene_red_block"}
    assert set(column_values(block, EPISODE)) == {3}
    # The shape and the true marker were logged once, at the frame's origin: they move with it.
    assert [c for _, c in row_values(block, "time", "Boxes3D:centers")] == [[0.0, 0.0, 0.0]]
    marker = rec["/world/scene/red_block/true_marker"]
    assert [p for _, p in row_values(marker, "time", "Points3D:positions")] == [[0.0, 0.0, 0.0]]
    # The blue block moved by less than SCENE_MOVE_M: its reset pose stands.
    assert len(row_values(rec["/world/scene/blue_block"], "time", "Transform3D:translation")) == 1
    assert "/world/scene/ghost" not in rec
    assert_scene_frames_hang_from_the_base(rec)


def test_raw_images_are_kept_when_asked_for(tmp_path: Path) -> None:
    rrd = tmp_path / "raw.rrd"
    tel = Telemetry(TelemetrySettings(mode="save", path=rrd, raw_images=True), None, None)
    tel.put(_tick(0, np.full((84, 84, 3), 7, np.uint8)))
    tel.close()
    rec = read_recording(rrd)
    assert "Image:buffer" in rec["/world/hand_camera/image"]["columns"]
    assert tel.ticks_logged == 1 and tel.tick_cpu_s > 0


def _tick(i: int, ego: np.ndarray | None = None) -> Tick:
    return Tick(
        time=0.1 * i,
        tick=i,
        q=np.zeros(7),
        gripper_width=0.081,  # a hair over the URDF's 2 x 0.04 m
        target=np.zeros(7),
        commanded=np.zeros(7),
        gripper_command=0.0,
        markers_cam=np.zeros((0, 3)),
        ego_image=ego,
        episode_tick=i,
    )


def test_finger_joints_stay_inside_the_urdf_limits() -> None:
    assert finger_position(0.0805) == 0.04 and finger_position(-0.001) == 0.0
    assert finger_position(0.05) == 0.025


def test_scene_objects_read_what_the_reply_states_and_skip_the_rest() -> None:
    scenario = {
        "scene": {
            "objects": [
                {
                    "name": "a",
                    "shape": "box",
                    "size": [0.05, 0.05, 0.05],
                    "position": [0.5, 0, 0.025],
                },
                {"name": "b", "shape": "torus", "size": [1, 1, 1], "position": [0, 0, 0]},
                {"name": "c", "shape": "box", "size": [0.05, 0.05], "position": [0, 0, 0]},
                "not an object",
            ]
        }
    }
    (a,) = scene_objects(scenario)
    assert a.name == "a" and a.position == (0.5, 0.0, 0.025) and a.yaw == 0.0
    assert scene_objects({}) == [] and scene_objects({"scene": {"objects": 3}}) == []


def test_the_hand_camera_mount_is_the_simulator_s() -> None:
    """HAND_FROM_EGO_CAMERA (the runtime's, torch- and pybullet-free) and the mount civil-sim
    records with its datasets, against the pose the simulator renders the hand camera from,
    at two arm configurations."""
    pb = pytest.importorskip("pybullet")
    from civil.sim_robot.scene import Scene
    from civil.sim_robot.world import HAND_LINK, HOME_Q, World, hand_from_ego_camera

    client = pb.connect(pb.DIRECT)
    try:
        world = World.create(client, Scene(), with_dynamics=False)
        for q in (HOME_Q, np.asarray(HOME_Q) + 0.3):
            world.reset_arm(q, gripper_open=True)
            pos, rot = world.link_pose(HAND_LINK)
            world_from_hand = np.eye(4)
            world_from_hand[:3, :3], world_from_hand[:3, 3] = rot, pos
            hand_from_camera = np.linalg.inv(world_from_hand) @ world.ego_camera_pose()
            np.testing.assert_allclose(hand_from_camera, HAND_FROM_EGO_CAMERA, atol=1e-6)
            np.testing.assert_allclose(hand_from_camera, hand_from_ego_camera(), atol=1e-9)
    finally:
        pb.disconnect(client)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


VIEWER_GOES_AWAY = """
import os, signal, sys, time
import numpy as np
from civil.runtime.app import Summary
from civil.runtime.cli import exit_status
from civil.runtime.telemetry import Telemetry, TelemetrySettings, Tick
tel = Telemetry(TelemetrySettings(mode="spawn", grpc_port=int(sys.argv[1])), None, None)
def ticks(first):
    for i in range(first, first + 20):
        tel.put(Tick(0.1 * i, i, np.zeros(7), 0.04, np.zeros(7), np.zeros(7), 0.0,
                     np.zeros((0, 3)), ego_image=np.full((84, 84, 3), i, np.uint8)))
        time.sleep(0.02)
ticks(0)
os.kill(int(open(sys.argv[2]).read()), signal.SIGKILL)  # the viewer goes away
ticks(20)
t0 = time.monotonic()
tel.close(timeout=0.5)
print("closed", round(time.monotonic() - t0, 2), "delivered", tel.delivered, flush=True)
sys.exit(exit_status(0, Summary(telemetry_delivered=tel.delivered)))
"""


def fake_viewer(folder: Path, listens: bool) -> Path:
    """A `rerun` on PATH as ``--rerun spawn`` starts it, writing its pid to
    ``folder/viewer.pid``: Rerun's own gRPC server on the port asked for (a viewer without
    a window), or one that starts and never listens (a viewer without a usable display)."""
    binary = Path(rerun_cli.__file__).with_name("rerun")
    run = f'{binary} --serve-grpc --port "$2"' if listens else "sleep 600"
    viewer = folder / "rerun"
    viewer.write_text(
        f"#!/bin/sh\necho $$ > {folder}/viewer.pid\nexec {run} </dev/null >/dev/null 2>&1\n"
    )
    viewer.chmod(0o755)
    return folder / "viewer.pid"


def stop_fake_viewer(pid_file: Path) -> None:
    with contextlib.suppress(FileNotFoundError, ProcessLookupError, ValueError):
        os.kill(int(pid_file.read_text()), signal.SIGKILL)


def _spawn_env(folder: Path) -> dict[str, str]:
    return {**os.environ, "PATH": f"{folder}:{os.environ['PATH']}", "DISPLAY": ":77"}


def test_a_viewer_that_goes_away_mid_run_costs_the_recording_not_the_exit(
    tmp_path: Path,
) -> None:
    """``spawn``, the viewer killed mid-run: logging goes on without blocking, close() waits
    at most about its timeout, and the process ends without the SDK's own wait at exit for
    the lost viewer (some ten seconds, measured)."""
    pid_file = fake_viewer(tmp_path, listens=True)
    t0 = time.monotonic()
    try:
        r = subprocess.run(
            [sys.executable, "-c", VIEWER_GOES_AWAY, str(_free_port()), str(pid_file)],
            capture_output=True,
            text=True,
            timeout=60,
            env=_spawn_env(tmp_path),
        )
    finally:
        stop_fake_viewer(pid_file)
    elapsed = time.monotonic() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    assert "delivered False" in r.stdout, (r.stdout, r.stderr[-2000:])
    assert float(r.stdout.split()[1]) < 2.0, r.stdout
    assert elapsed < 10.0, (elapsed, r.stderr[-2000:])


def test_spawn_gives_up_on_a_viewer_that_never_listens(tmp_path: Path) -> None:
    pid_file = fake_viewer(tmp_path, listens=False)
    old = dict(os.environ)
    os.environ.update(_spawn_env(tmp_path))
    t0 = time.monotonic()
    try:
        with pytest.raises(TelemetryError, match="did not listen"):
            spawn_viewer(_free_port(), timeout=2.0)
    finally:
        os.environ.clear()
        os.environ.update(old)
    assert time.monotonic() - t0 < 5.0
    pid = int(pid_file.read_text())
    with pytest.raises(ProcessLookupError):  # the viewer it started is stopped
        os.kill(pid, 0)


def test_serve_goes_on_when_a_viewer_connects_and_goes_away(tmp_path: Path) -> None:
    """``serve`` with a real client (Rerun's own, saving what it receives) that is killed
    mid-run: nothing is dropped, and close() returns at once."""
    port = _free_port()
    tel = Telemetry(TelemetrySettings(mode="serve", grpc_port=port), None, None)
    binary = Path(rerun_cli.__file__).with_name("rerun")
    got = tmp_path / "client.rrd"
    client = subprocess.Popen(
        [str(binary), f"rerun+http://127.0.0.1:{port}/proxy", "--save", str(got)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for i in range(40):
            tel.put(_tick(i, np.full((84, 84, 3), i, np.uint8)))
            time.sleep(0.05)
            if i == 25:
                client.kill()
                client.wait()
        t0 = time.monotonic()
        tel.close(timeout=1.0)
        assert time.monotonic() - t0 < 2.0
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    assert tel.dropped == 0 and tel.ticks_logged == 40
    assert got.exists() and got.stat().st_size > 0  # the client did receive the stream


def test_the_hand_camera_hangs_at_the_mount_the_model_gives(tmp_path: Path) -> None:
    """A model whose metadata gives the hand camera's mount puts the camera there; one
    without (exported before the field) at the simulator's."""
    K = np.array([[54.7, 0, 42], [0, 54.7, 42], [0, 0, 1]])
    mount = np.eye(4)
    mount[:3, 3] = [0.07, -0.01, 0.05]
    for name, given, want in (("given", mount, mount), ("old", None, HAND_FROM_EGO_CAMERA)):
        rrd = tmp_path / f"{name}.rrd"
        tel = Telemetry(TelemetrySettings(mode="save", path=rrd), K, None, ego_K=K, ego_mount=given)
        tel.close()
        rec = read_recording(rrd)
        (translation,) = column_values(rec["/world/hand_camera"], "Transform3D:translation")
        np.testing.assert_allclose(np.ravel(translation), want[:3, 3], atol=1e-6)
