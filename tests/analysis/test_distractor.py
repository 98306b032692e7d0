"""civil.analysis.distractor: where a pick policy's gripper closing counts, and real
rollouts of the shipped model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from civil.analysis import distractor

ROOT = Path(__file__).resolve().parents[2]


def test_closing_is_put_on_the_nearest_spot_within_reach() -> None:
    red, green = np.array([0.5, 0.1]), np.array([0.45, -0.2])
    classify = distractor.classify
    assert classify(None, red, green) == "never"
    assert classify(np.array([0.51, 0.11]), red, green) == "red"
    assert classify(np.array([0.45, -0.18]), red, green) == "green"
    assert classify(np.array([0.60, 0.10]), red, green) == "red+offset"  # the training offset
    assert classify(np.array([0.55, 0.10]), red, green) == "elsewhere"  # 5 cm from either
    ball = np.array([0.40, 0.0])
    assert classify(np.array([0.41, 0.01]), red, green, ball) == "ball"  # the target's colour
    assert classify(np.array([0.41, 0.01]), red, green) == "elsewhere"  # a scene without it


def test_probe_runs_the_shipped_model_and_summarises(capsys) -> None:
    model = ROOT / "runtime" / "models" / "pick"
    assert distractor.main([str(model), "--episodes", "3", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)[str(model)]
    summary, episodes = result["summary"], result["episodes"]
    assert summary["episodes"] == 3 and len(episodes) == 3
    for e in episodes:  # where it closed, beside where the block stood
        assert len(e["red_xy"]) == 2 and (e["close_xy"] is None or len(e["close_xy"]) == 2)
    assert sum(summary[f"closed_{k}"] for k in distractor.OUTCOMES) == pytest.approx(1.0)
    # The shipped model's explicit features place the block within a few centimetres in
    # most episodes (the current model: 9 mm median on these three, all of them successes).
    assert summary["marker_error_mm_median"] < 50


def test_true_explicit_feeds_the_policy_the_blocks_normalised_pose(monkeypatch):
    from civil.dataset.annotate import marker_readings, visible
    from civil.runtime.policy import PolicyRunner
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import sample_scenario
    from civil.sim_robot.world import static_camera_pose

    class Recording(PolicyRunner):
        def __init__(self, *a) -> None:
            super().__init__(*a)
            self.pushed: list[np.ndarray] = []

        def push(self, state, static, ego) -> None:
            self.pushed.append(static.explicit)
            super().push(state, static, ego)

    runner = Recording(ROOT / "runtime" / "models" / "pick")
    norm = {k: np.asarray(v) for k, v in runner.meta.common["normalisation"].items()}
    monkeypatch.setattr(distractor, "MAX_STEPS", 3)
    env = SimEnv(render=True)
    try:
        obs = env.reset(sample_scenario("pick", "test", 500000))
        block = env.world.objects["red block"]
        truth = marker_readings(
            [env.world.object_pose("red block")],
            visible(obs.static_seg, [block]),
            static_camera_pose(),
        )
        encoded = runner.encode_static(obs.static).explicit
        distractor.rollout(env, runner, 500000, true_explicit=True)
    finally:
        env.close()
    assert not np.isnan(truth).any()  # the block is in view at the start
    want = (truth - norm["marker_mean"]) / norm["marker_std"]
    np.testing.assert_allclose(runner.pushed[0], want, rtol=1e-5, atol=1e-5)
    assert not np.allclose(runner.pushed[0], encoded, atol=1e-3)  # not the encoder's output
