"""civil-eval end to end: the shipped model on test scenarios through the full runtime, its
summary, each episode's record and the plot."""

from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import pytest

from civil.sim_robot.tasks import sample_scenario
from tests.runtime.test_run import last_json, run_module

# The simulated Franka renders its cameras and the runtime keeps its policy rate in real
# time: README's test command runs these alone, after the rest have run on both cores.
pytestmark = pytest.mark.realtime


def civil_eval(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return run_module("civil.runtime.evaluate", *args, timeout=timeout)


def test_eval_reports_each_episode_where_its_target_stood(tmp_path: Path) -> None:
    plot = tmp_path / "eval.png"
    r = civil_eval(
        "--robot", "sim", "--split", "test", "--seed", "500003", "--episodes", "2",
        "--plot", str(plot), "--retries", "3", "--json",
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(r.stdout.splitlines()) == 1  # the progress bar stays on stderr
    assert "2/2" in r.stderr
    s = last_json(r.stdout)
    eps = s["per_episode"]
    assert [e["seed"] for e in eps] == [500003, 500004] and s["episodes"] == 2
    for e in eps:
        scenario = sample_scenario("pick", "test", e["seed"])
        target = next(o for o in scenario.scene.objects if o.name == scenario.target)
        assert e["seen"] is scenario.seen
        assert e["target_xy"] == [float(v) for v in target.position[:2]]
        assert 0 < e["steps"] <= 200  # 20 s at the policy's 10 Hz
    assert s["successes"] == sum(e["success"] for e in eps)
    assert s["seen_episodes"] == sum(e["seen"] for e in eps)
    assert s["seen_episodes"] + s["unseen_episodes"] == 2
    # Which variant ran, and how the runtime kept up.
    assert s["model_precision"] == "float32"
    assert isinstance(s["deadline_misses"], int) and s["policy_tick_ms_p50"] > 0
    assert s["frame_to_target_ms_p50"] > 0
    img = cv2.imread(str(plot))
    assert img is not None and img.shape == (320, 480, 3)


def test_eval_of_a_missing_model_is_one_line_and_nonzero(tmp_path: Path) -> None:
    r = civil_eval(
        "--robot", "sim", "--model", str(tmp_path / "none"), "--episodes", "1", timeout=60
    )
    assert r.returncode != 0
    lines = [
        line for line in r.stderr.strip().splitlines() if line and "pybullet build" not in line
    ]
    assert len(lines) == 1 and "civil-eval" in lines[0], r.stderr
    assert not (tmp_path / "none").exists()


def test_a_reply_that_does_not_place_its_target_gives_no_position() -> None:
    from civil.runtime.app import _target_xy

    block = {"name": "red block", "position": [0.5, -0.1, 0.025]}
    assert _target_xy({"target": "red block", "scene": {"objects": [block]}}) == [0.5, -0.1]
    for reply in (
        {},  # another driver's reply
        {"target": "red block", "scene": [block]},
        {"target": "red block", "scene": {"objects": "red block"}},
        {"target": "blue block", "scene": {"objects": [block]}},
        {
            "target": "red block",
            "scene": {"objects": [{"name": "red block", "position": ["x", 1]}]},
        },
        {"target": "red block", "scene": {"objects": [{"name": "red block", "position": [0.5]}]}},
        {"target": "red block", "scene": {"objects": [None, 3]}},
    ):
        assert _target_xy(reply) is None, reply
