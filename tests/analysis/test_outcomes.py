"""civil.analysis.outcomes: where a light or stack policy went down, which object it
chose, and whether it followed the toy block's colour instead of the light."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from civil.analysis import outcomes

ROOT = Path(__file__).resolve().parents[2]


def test_the_decisive_point_goes_to_the_nearer_object_within_reach() -> None:
    target, other = np.array([0.50, 0.15]), np.array([0.50, -0.15])
    assert outcomes.classify(None, target, other, 0.05) == "never"
    assert outcomes.classify(np.array([0.51, 0.13]), target, other, 0.05) == "target"
    assert outcomes.classify(np.array([0.49, -0.12]), target, other, 0.05) == "other"
    assert outcomes.classify(np.array([0.50, 0.0]), target, other, 0.05) == "elsewhere"
    from civil.sim_robot.tasks import sample_scenario

    for task in ("light", "stack"):
        sc = sample_scenario(task, "test", 0)
        other = outcomes.other_object(sc.marked, sc.target)
        assert other != sc.target and {other, sc.target} == set(sc.marked)


def test_the_moment_is_the_first_release_or_the_lowest_press() -> None:
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import BLOCK, sample_scenario

    env = SimEnv(render=False)
    try:
        stack = sample_scenario("stack", "test", 0)
        env.reset(stack)
        m = outcomes.Moment(env, stack)
        m.watch(True, True)  # still held: no moment yet
        assert m.point is None and m.outcome == "never" and m.chose == ""
        red = env.world.object_pose("red block")[0]
        m.watch(True, False)  # the release, where the red block is now
        m.watch(True, False)  # a later one does not move it
        np.testing.assert_allclose(m.point, red[:2])
        assert m.height == pytest.approx(red[2] - (m.target[2] + BLOCK))
        d = [np.linalg.norm(np.asarray(red[:2]) - p[:2]) for p in (m.target, m.other)]
        assert (m.to_target_m, m.to_other_m) == pytest.approx(d)
        assert m.chose == (stack.target if d[0] <= d[1] else m.names[1])
        light = sample_scenario("light", "test", 0)
        env.reset(light)
        m = outcomes.Moment(env, light)
        m.watch(False, False)  # the hand starts high above the table: no press
        assert m.point is None and np.isnan(m.to_target_m)
        m.end(success=False)  # nor after an episode that failed
        assert m.point is None and m.outcome == "never"
        m.end(success=True)  # a press that counted above LOW_M: where the hand is
        np.testing.assert_allclose(m.point, env.world.grasp_pose()[0][:2])
        assert m.outcome != "never"
    finally:
        env.close()


def _row(target: str, chose: str, torn: bool, success: bool = False) -> dict:
    return {
        "success": success,
        "outcome": "target" if chose == target else "other",
        "chose": chose,
        "target": target,
        "toy_contradicts": torn,
        "to_target_m": 0.02 if chose == target else 0.2,
        "to_other_m": 0.2 if chose == target else 0.02,
        "marker_error_m": [np.nan, np.nan],
    }


def test_follows_toy_counts_only_the_scenarios_where_the_toy_contradicts_the_light() -> None:
    g, b = "green button", "blue button"
    rows = [
        _row(g, g, torn=False, success=True),  # light and toy agree: says nothing
        _row(g, b, torn=False),
        _row(g, b, torn=True),  # chose what the toy said
        _row(b, g, torn=True),  # the same
        _row(b, b, torn=True),  # chose by the light
    ]
    s = outcomes.summarise(rows)
    assert s["toy_contradicts"] == 3
    assert s["follows_toy"] == pytest.approx(2 / 3)
    assert s["chose_target"] == pytest.approx(2 / 5)
    assert s["success_rate"] == pytest.approx(1 / 5)
    assert sum(s[f"went_{k}"] for k in outcomes.OUTCOMES) == pytest.approx(1.0)


def test_a_pick_model_is_refused_with_a_one_line_error(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        outcomes.main([str(ROOT / "runtime" / "models" / "pick"), "--episodes", "1"])
    assert exc.value.code == 2
    assert "a pick model" in capsys.readouterr().err
