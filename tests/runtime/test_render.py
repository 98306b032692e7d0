"""A one-episode recording of the shipped model on the simulated Franka, rendered in Rerun's
web viewer under headless Chromium (scripts/render_recording.py): no view reports an
error or a warning, and the 3D view shows the robot's meshes.

Meshes present: in the screenshot, the share of neutral grey pixels (the Franka's shaded
meshes; the view's background is white and its grid fainter than 215) inside the 3D view,
the top of the blueprint's middle column (runtime/telemetry.py ``_send_blueprint``). With
the meshes it was 12-13 %; with the meshes missing (panda.urdf's ``package://`` paths
unresolved) the view is an empty grid, 0.3 %, and a view still waiting for its transforms
0.0 %. One render took 36 s on an idle 2-core machine, 56-89 s beside two trainings; the
render script is asked to stop at 240 s.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "render_recording.py"
CHROMIUM = next(
    (p for p in ("chromium", "chromium-browser", "google-chrome") if shutil.which(p)), None
)

# The runtime records in real time; the browser renders in software for a minute or two.
pytestmark = [
    pytest.mark.realtime,
    pytest.mark.browser,
    pytest.mark.skipif(
        CHROMIUM is None, reason="Chromium is not installed (apt-get install chromium)"
    ),
    # In a CI rehearsal on an idle 2-core machine (2026-12-22) the Rerun web server and
    # Chromium's renderer each ran a full core for 18 minutes on one render, past the
    # script's own 240 s bound and the test's 300 s (the kill of the script left the
    # pipes to its children open); 36-89 s otherwise. On request until that is fixed.
    pytest.mark.skipif(
        os.environ.get("CIVIL_BROWSER_TESTS") != "1",
        reason="a render can run for many minutes on 2 cores: set CIVIL_BROWSER_TESTS=1",
    ),
]


def render(rrd: Path, png: Path, *extra: str) -> tuple[int, dict]:
    cmd = [sys.executable, str(SCRIPT), str(rrd), "--out", str(png), "--json"]
    proc = subprocess.run(
        [*cmd, "--timeout", "240", *extra],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode in (0, 1), proc.stderr  # 2: it could not render at all
    return proc.returncode, json.loads(proc.stdout.splitlines()[-1])


def grey_share(png: Path) -> float:
    """Share of neutral grey pixels, value 120 to 215, in the 3D view: the top half of the
    middle of the blueprint's three equal columns, less the view's header and borders."""
    from PIL import Image

    rgb = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = rgb.shape
    mid = rgb[int(h * 0.06) : int(h * 0.49), int(w * 0.34) : int(w * 0.66)]
    value = mid.mean(-1)
    grey = (mid.max(-1) - mid.min(-1) < 16) & (value >= 120) & (value <= 215)
    return float(grey.mean())


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rrd = tmp_path_factory.mktemp("render") / "run.rrd"
    cmd = [sys.executable, "-m", "civil.runtime.cli", "--robot", "sim", "--episodes", "1"]
    # Up to three tries: on a loaded machine the driver's watchdog may stop the arm (exit
    # 1), as civil-eval's --retries allows for.
    for _ in range(3):
        proc = subprocess.run(
            [*cmd, "--rerun", f"save:{rrd}"], capture_output=True, text=True, timeout=240
        )
        if proc.returncode != 1:
            break
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return rrd


def test_no_view_reports_an_error_and_the_3d_view_shows_the_robots_meshes(
    recording: Path, tmp_path: Path
) -> None:
    png = tmp_path / "run.png"
    rc, report = render(recording, png)
    views = {v["name"]: v for v in report["views"]}
    assert views["robot"]["kind"] == "3D" and views["robot"]["origin"] == "/world"
    assert {"static camera", "hand camera", "events"} <= set(views)
    assert report["problems"] == [] and rc == 0, report["problems"]
    assert grey_share(png) > 0.03
