"""civil-run with civil-franka against a real franky-sim: the shipped model, cameras from
video files (a real robot's cameras are OpenCV devices), one whole episode."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from civil.franka.launch import FrankySim
from tests.runtime.test_run import civil_run_past_command_gaps

pytestmark = pytest.mark.realtime


def _video(path: Path, size: int, seconds: float = 90.0, fps: float = 10.0) -> str:
    """A table-coloured video with a red block drifting across it (BGR, mp4)."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (size, size))
    assert out.isOpened()
    for i in range(int(seconds * fps)):
        frame = np.full((size, size, 3), (120, 150, 170), np.uint8)
        x = int(size * (0.2 + 0.6 * (i % 100) / 100))
        cv2.rectangle(
            frame, (x, size // 2), (x + size // 10, size // 2 + size // 10), (0, 0, 200), -1
        )
        out.write(frame)
    out.release()
    return str(path)


def test_civil_run_starts_civil_franka_and_runs_an_episode_without_a_safety_stop(
    franky_sim: FrankySim, tmp_path: Path
) -> None:
    """``civil-run --robot NAME --fci-ip HOST`` starts the driver as ``--robot sim`` starts
    civil-sim: one episode to its time limit (franky-sim has no task to succeed at), no
    safety stop, the FR3's limits from the driver's ROBOT_INFO, every command delivered."""
    static = _video(tmp_path / "static.mp4", 200)
    ego = _video(tmp_path / "ego.mp4", 84)
    r = civil_run_past_command_gaps(
        "--robot", "frrun", "--fci-ip", franky_sim.host, "--realtime", "ignore",
        "--episodes", "1", "--camera", f"static={static}", "--camera", f"ego={ego}",
        "--json", "-v",
    )  # fmt: skip
    lines = [line for line in r.stdout.splitlines() if line.startswith("{")]
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(lines[-1])
    assert s["episodes"] == 1 and s["stopped_by"] is None, s
    assert s["steps"] > 50 and s["command_gaps"] == 0, s
    assert "is a fr3: planning within the stricter limits" in r.stderr
    assert s["driver"] is not None and s["driver"]["commands_received"] > 0, s
