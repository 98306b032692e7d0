"""What a saved Rerun recording holds, read back with the SDK's own reader: the Franka's
meshes as assets, the camera and the markers in the robot's frame tree, the episode
timeline and the events. No simulator here (test_run.py records a real episode)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from civil.runtime.telemetry import (
    BASE_FRAME,
    EPISODE,
    STATIC_CAMERA_FRAME,
    Event,
    Telemetry,
    TelemetrySettings,
    Tick,
    franka_urdf,
)

rerun = pytest.importorskip("rerun")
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
    markers = rec["/world/static_camera/markers"]
    assert STATIC_CAMERA_FRAME in str(column_values(markers, "CoordinateFrame:frame"))
    assert BASE_FRAME in str(column_values(rec["/world"], "CoordinateFrame:frame"))


def test_a_saved_recording_holds_the_robot_s_meshes_and_one_frame_tree(tmp_path: Path) -> None:
    assert franka_urdf() is not None
    rrd = tmp_path / "t.rrd"
    K = np.array([[180.0, 0, 100], [0, 180.0, 100], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 0.0, 0.8]
    tel = Telemetry(TelemetrySettings(mode="save", path=rrd), K, pose)
    for episode in (7, 8):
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
                )
            )
        tel.put(Event(0.3, f"episode {episode} success", episode=episode, success=True))
    tel.put(Event(0.4, "run completed"))
    tel.close()
    assert tel.dropped == 0
    rec = read_recording(rrd)
    assert_robot_tree(rec)
    q = rec["/robot/q/j1"]
    assert EPISODE in q["timelines"] and {7, 8} <= set(column_values(q, EPISODE))
    texts = str(column_values(rec["/events"], "TextLog:text"))
    assert "episode 7 success" in texts and "run completed" in texts
    assert "Points3D:positions" in rec["/world/static_camera/markers"]["columns"]
