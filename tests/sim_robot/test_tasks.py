"""Tasks as data, the train/test distributions, success detectors and the scripted experts."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from civil.dataset.annotate import apply_mask, boxes, marker_readings, mask_from_boxes, visible
from civil.sim_robot.env import SimEnv
from civil.sim_robot.expert import ScriptedExpert
from civil.sim_robot.tasks import (
    PICK_OFFSET,
    PICK_SEEN,
    TASKS,
    TOY_OFF_RGBA,
    TOY_ON_RGBA,
    Scenario,
    ScenarioError,
    load_scenarios,
    sample_scenario,
    save_scenarios,
    scenario_set,
)


def _pos(s: Scenario, name: str) -> tuple[float, ...]:
    return next(o.position for o in s.scene.objects if o.name == name)


def _rgba(s: Scenario, name: str) -> tuple[float, ...]:
    return next(o.rgba for o in s.scene.objects if o.name == name)


def test_sampling_is_deterministic_and_splits_differ() -> None:
    a = sample_scenario("pick", "train", 7)
    assert a.to_json() == sample_scenario("pick", "train", 7).to_json()
    assert a.to_json() != sample_scenario("pick", "test", 7).to_json()


def test_pick_distractor_is_correlated_in_train_only() -> None:
    train = scenario_set("pick", "train", 0, 50)
    for s in train:
        red, green = _pos(s, "red block"), _pos(s, "green block")
        assert (green[0] - red[0], green[1] - red[1]) == pytest.approx(PICK_OFFSET, abs=1e-9)
        assert s.seen and abs(red[1]) >= 0.12
    test = scenario_set("pick", "test", 0, 50)
    offsets = [(_pos(s, "green block")[0] - _pos(s, "red block")[0]) for s in test]
    assert np.std(offsets) > 0.05
    assert 0 < sum(s.seen for s in test) < len(test)  # seen and unseen regions both tested
    assert any(abs(_pos(s, "red block")[1]) < 0.12 for s in test)  # the middle of the table


def test_pick_shares_the_targets_colour_with_a_ball_and_its_prompts_name_the_block() -> None:
    from civil.sim_robot.collect import packaged_grounder

    ground = packaged_grounder()
    for split in ("train", "test"):
        for s in scenario_set("pick", split, 0, 20):
            assert _rgba(s, "red ball") == _rgba(s, "red block")
            assert ground(list(s.prompts), s) == ("red block",), s.prompts


@pytest.mark.parametrize("task", ["light", "stack"])
def test_toy_colour_tracks_the_light_in_train_only(task: str) -> None:
    train = scenario_set(task, "train", 0, 40)
    assert all(
        _rgba(s, "toy block") == (TOY_ON_RGBA if s.light_on else TOY_OFF_RGBA) for s in train
    )
    test = scenario_set(task, "test", 0, 60)
    agree = [_rgba(s, "toy block") == (TOY_ON_RGBA if s.light_on else TOY_OFF_RGBA) for s in test]
    assert 0.25 < np.mean(agree) < 0.75
    assert {s.light_on for s in train} == {True, False}
    target = (
        {True: "green button", False: "blue button"}
        if task == "light"
        else {True: "blue block", False: "pink block"}
    )
    assert all(s.target == target[s.light_on] for s in train + test)


def test_light_buttons_take_either_side_in_train_and_anywhere_in_test() -> None:
    """In training one button stands on each side, the side drawn per scenario: where a
    button stands never says which one it is, only its colour does."""
    train = scenario_set("light", "train", 0, 60)
    green_left = [_pos(s, "green button")[1] > 0 for s in train]
    for s in train:
        green, blue = _pos(s, "green button"), _pos(s, "blue button")
        assert green[1] * blue[1] < 0 and min(abs(green[1]), abs(blue[1])) >= 0.08
        assert s.seen
    assert 0.25 < np.mean(green_left) < 0.75
    test = scenario_set("light", "test", 0, 60)
    assert 0 < sum(s.seen for s in test) < len(test)
    assert any(abs(_pos(s, s.target)[1]) < 0.08 for s in test if not s.seen)


def test_objects_never_overlap() -> None:
    for task in TASKS:
        for s in scenario_set(task, "test", 0, 30):
            xy = [
                o.position[:2]
                for o in s.scene.objects
                if o.name not in ("lamp post", "light bulb") and o.name != s.in_gripper
            ]
            gaps = [math.dist(a, b) for i, a in enumerate(xy) for b in xy[i + 1 :]]
            assert min(gaps) >= 0.0999


def test_scenario_files_round_trip_and_refuse_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    scenarios = scenario_set("stack", "test", 3, 4)
    save_scenarios(path, scenarios)
    assert [s.to_json() for s in load_scenarios(path)] == [s.to_json() for s in scenarios]

    def refused(doc: object, match: str) -> None:
        path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
        with pytest.raises(ScenarioError, match=match) as info:
            load_scenarios(path)
        assert "\n" not in str(info.value)

    good = scenarios[0].to_dict()
    refused("{not json", "not valid JSON")
    refused({"format": 1, "scenarios": []}, "no scenarios")
    refused({"format": 9, "scenarios": [good]}, "format 9")
    refused(
        {"format": 1, "scenarios": [{**good, "colour": 1}]},
        r"scenario 0: unknown fields \['colour'\]",
    )
    refused(
        {"format": 1, "scenarios": [good, {**good, "target": "purple cow"}]},
        "scenario 1: scenario target",
    )
    refused({"format": 1, "scenarios": [{**good, "light_on": "yes"}]}, "light_on must be bool")
    bad_obj = {**good, "scene": {**good["scene"], "objects": [{"name": "x", "rgba": [2, 0, 0, 1]}]}}
    refused({"format": 1, "scenarios": [bad_obj]}, "rgba")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenarios(tmp_path / "missing.json")


@pytest.fixture(scope="module")
def env():
    e = SimEnv(render=False)
    yield e
    e.close()


def _run_expert(env: SimEnv, scenario: Scenario, steps: int = 150) -> bool:
    env.reset(scenario)
    assert not env.success()  # nothing is solved at the start
    expert = ScriptedExpert(env.world, scenario)
    for _ in range(steps):
        u = expert.act()
        assert np.all(np.abs(u[:7]) <= np.array([2.175] * 4 + [2.61] * 3))
        env.step(u)
        if env.success() or env.failed:
            break
    return env.success()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("split", ["train", "test"])
def test_expert_solves_a_sample_of_scenarios(env: SimEnv, task: str, split: str) -> None:
    results = [_run_expert(env, s) for s in scenario_set(task, split, 100, 3)]
    assert all(results), results


def test_pressing_the_wrong_button_fails_for_good(env: SimEnv) -> None:
    s = sample_scenario("light", "train", 5)
    wrong = "blue button" if s.target == "green button" else "green button"
    flipped = Scenario(**{**s.__dict__, "target": wrong})
    env.reset(s)
    expert = ScriptedExpert(env.world, flipped)  # an expert that goes for the other button
    for _ in range(80):
        env.step(expert.act())
        env.success()
        if env.failed:
            break
    assert env.failed and not env.success()


def test_masks_are_zero_outside_the_boxes_and_markers_see_the_block() -> None:
    e = SimEnv(render=True)
    try:
        s = sample_scenario("pick", "train", 1)
        obs = e.reset(s)
        red = e.world.objects["red block"]
        bulb = e.world.objects["light bulb"]
        rows = boxes(obs.static_seg, [red, bulb])
        assert not np.isnan(rows).any()
        mask = mask_from_boxes(obs.static_seg.shape, rows)
        masked = apply_mask(obs.static, mask)
        assert masked[mask == 0].max() == 0
        inside = obs.static_seg == red
        assert np.array_equal(masked[inside], obs.static[inside])  # the block is kept whole
        b = marker_readings(
            [e.world.object_pose("red block")], visible(obs.static_seg, [red]), obs.static_pose
        )
        # The reading is the block's position in the static camera frame: it projects onto the block.
        from civil.sim_robot.world import STATIC_CAMERA

        uvw = STATIC_CAMERA.intrinsics() @ b[:3]
        u, v = uvw[0] / uvw[2], uvw[1] / uvw[2]
        x0, y0, x1, y1 = rows[0]
        assert x0 <= u <= x1 and y0 <= v <= y1
        hidden = marker_readings([e.world.object_pose("red block")], [False], obs.static_pose)
        assert np.isnan(hidden).all()
    finally:
        e.close()


@pytest.mark.parametrize("keep_robot", [True, False])
def test_masked_images_keep_the_robot_only_when_asked(keep_robot: bool) -> None:
    from civil.sim_robot.collect import Annotator

    e = SimEnv(render=True)
    try:
        s = sample_scenario("pick", "train", 1)
        obs = e.reset(s)
        annotator = Annotator(lambda prompts, scenario: ("red block",), keep_robot=keep_robot)
        rows = annotator.frame(e, obs, s, ("red block",), ("red block",))
        robot = obs.static_seg == e.world.robot
        assert robot.sum() > 100  # the arm is in view of the static camera
        kept = rows["static_mask"][robot].mean()
        if keep_robot:
            assert kept == 1.0
            assert rows["ego_mask"][obs.ego_seg == e.world.robot].min() == 1
        else:
            assert kept < 0.05  # only where the block's box overlaps the arm
        # The other objects stay masked out either way.
        ball = obs.static_seg == e.world.objects["red ball"]
        assert ball.any() and rows["static_mask"][ball].max() == 0
    finally:
        e.close()


@given(
    st.floats(0.2, 0.8),
    st.floats(-0.5, 0.5),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
)
def test_distance_from_a_region_is_to_its_nearest_point(x, y, u, v) -> None:
    r = PICK_SEEN[0]
    d = r.distance((x, y))
    assert (d == 0.0) is r.contains((x, y), tol=0.0)
    nearest = (min(max(x, r.x[0]), r.x[1]), min(max(y, r.y[0]), r.y[1]))
    assert r.contains(nearest) and math.isclose(d, math.dist((x, y), nearest), abs_tol=1e-12)
    inside = (r.x[0] + u * (r.x[1] - r.x[0]), r.y[0] + v * (r.y[1] - r.y[0]))
    assert d <= math.dist((x, y), inside) + 1e-12  # no point of the region is nearer
