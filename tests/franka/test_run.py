"""civil-run with civil-franka against a real franky-sim: the shipped model, cameras from
video files (a real robot's cameras are OpenCV devices), one whole episode."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from civil.franka.launch import FrankySim, start_franky_sim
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


def test_civil_run_stops_cleanly_when_the_robot_is_lost_mid_episode(tmp_path: Path) -> None:
    """franky-sim killed while civil-run drives it through civil-franka: the joint states
    stop (civil-franka's loop waits on the dead connection) and the driver reports FAULT or
    is lost; civil-run stops on the first of them, the arm ramped to rest, and exits 1
    naming it, no traceback."""
    static = _video(tmp_path / "static.mp4", 200)
    ego = _video(tmp_path / "ego.mp4", 84)
    sim = start_franky_sim()
    try:
        proc = subprocess.Popen(
            [
                sys.executable, "-m", "civil.runtime.cli", "--robot", "frlost",
                "--fci-ip", sim.host, "--realtime", "ignore", "--episodes", "1",
                "--camera", f"static={static}", "--camera", f"ego={ego}", "--json", "-v",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
        reader.start()
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if any("episode 0: running" in line for line in lines):
                break
            time.sleep(0.2)
        time.sleep(2.0)  # into the episode
        assert proc.poll() is None, "".join(lines)[-3000:]
        sim.proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        reader.join(timeout=10)  # stderr read to its end by the reader alone
        assert proc.stdout is not None
        out, err = proc.stdout.read(), "".join(lines)
        assert proc.returncode == 1, err[-3000:]
        s = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
        assert s["stopped_by"] in ("stale_state", "driver_fault", "driver_lost"), s
        assert s["episodes"] == 0 and s["steps"] > 0, s
        assert f"arm stopped ({s['stopped_by']})" in err and "Traceback" not in err
    finally:
        sim.kill()
