"""The executed-action perturbation of collection (the demonstrations' corrections)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from civil.runtime.limits import FRANKA
from civil.sim_robot.collect import ACTION_NOISE, NOISE_FADE_M, ActionNoise, CollectConfig
from civil.sim_robot.expert import JOINT_SPEED_CAP

FAR = 1.0  # m from the waypoint: no fading


def expert_action(rng: np.random.Generator) -> np.ndarray:
    return np.append(rng.uniform(-0.5, 0.5, 7), rng.integers(2))


def test_no_noise_leaves_actions_alone() -> None:
    rng = np.random.default_rng(0)
    noise = ActionNoise(0.0, seed=1)
    for _ in range(20):
        u = expert_action(rng)
        assert np.array_equal(noise(u, FAR), u)


def test_noise_perturbs_joints_only_within_the_expert_cap_and_is_seeded() -> None:
    rng = np.random.default_rng(0)
    a, b = ActionNoise(0.5, seed=7), ActionNoise(0.5, seed=7)
    cap = FRANKA.dq_max * JOINT_SPEED_CAP
    changed = 0
    for _ in range(200):
        u = expert_action(rng)
        out = a(u, FAR)
        assert np.array_equal(out, b(u, FAR))
        assert out[7] == u[7]
        assert np.all(np.abs(out[:7]) <= cap + 1e-12)
        changed += not np.allclose(out, u)
    assert changed == 200


def test_noise_has_the_stated_spread_and_drifts_over_steps() -> None:
    std = 0.15  # rad/s
    noise = ActionNoise(std, seed=3)
    u = np.append(np.full(7, 1e-3), 0.0)  # a slow motion: the cap never clips the noise
    d = np.array([noise(u, FAR)[:7] - u[:7] for _ in range(20000)])
    assert np.std(d) == pytest.approx(std, rel=0.08)
    lag1 = np.mean([np.corrcoef(d[:-1, j], d[1:, j])[0, 1] for j in range(7)])
    assert lag1 == pytest.approx(noise.rho, abs=0.05)


def test_noise_fades_near_a_waypoint_and_never_moves_an_arm_held_still() -> None:
    noise = ActionNoise(0.5, seed=2)
    u = np.append(np.full(7, 0.1), 0.0)
    for _ in range(10):
        noise(u, FAR)  # let the perturbation build up
    assert np.array_equal(noise(u, 0.0), u)
    half = noise(u, NOISE_FADE_M / 2)[:7] - u[:7]
    full = noise.value
    np.testing.assert_allclose(half, full / 2, atol=1e-12)
    held = np.append(np.zeros(7), 1.0)  # the expert holds the arm while the gripper closes
    assert np.array_equal(noise(held, FAR), held)


def test_a_negative_noise_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="action_noise"):
        CollectConfig(task="pick", out=tmp_path / "x.hdf5", action_noise=-0.1)


def test_collected_demonstrations_record_the_noise(tiny_pick_dataset: Path) -> None:
    with h5py.File(tiny_pick_dataset, "r") as f:
        demos = list(f["data"].values())
        assert demos and all(g.attrs["action_noise"] == ACTION_NOISE for g in demos)
        cap = FRANKA.dq_max * JOINT_SPEED_CAP
        assert all(np.all(np.abs(g["actions"][:, :7]) <= cap + 1e-6) for g in demos)


def test_a_controller_drives_in_the_experts_place_and_its_frames_are_annotated() -> None:
    from civil.dataset.annotate import marker_readings, visible
    from civil.sim_robot.collect import Annotator, run_episode
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import sample_scenario
    from civil.sim_robot.world import static_camera_pose

    scenario = sample_scenario("pick", "test", 3)
    u = np.array([0.2, -0.1, 0.0, 0.1, 0.0, 0.15, 0.0, 0.0], np.float32)
    seen: list[np.ndarray] = []

    def controller(obs) -> np.ndarray:
        seen.append(obs.state)
        return u

    env = SimEnv(render=True)
    try:
        annotator = Annotator(lambda prompts, sc: ("red block",))
        episode, ok = run_episode(
            env, scenario, annotator, ("red block",), 5, record_actions=True, controller=controller
        )
        block = env.world.objects["red block"]
        pose = env.world.object_pose("red block")
        truth = marker_readings(
            [pose], visible(env.observe().static_seg, [block]), static_camera_pose()
        )
        with pytest.raises(ValueError, match="controller"):
            run_episode(
                env,
                scenario,
                annotator,
                ("red block",),
                2,
                record_actions=False,
                noise=ActionNoise(0.1, seed=0),
                controller=controller,
            )
    finally:
        env.close()
    assert not ok and len(episode) == 5
    np.testing.assert_array_equal(episode.actions, np.tile(u, (5, 1)))  # what was executed
    np.testing.assert_array_equal(episode.state, np.stack(seen))  # what it was shown
    moved = episode.state[-1, :7] - episode.state[0, :7]
    assert np.all(np.sign(moved[[0, 1, 3, 5]]) == np.sign(u[[0, 1, 3, 5]]))
    # The untouched block's marker reading is the simulator's, on every frame.
    np.testing.assert_allclose(episode.markers[-1], truth, atol=1e-4)
    assert episode.static_mask.any() and episode.static_mask.mean() < 0.2


def test_a_stack_demonstration_keeps_the_gripper_opening_after_success(tmp_path: Path) -> None:
    from civil.sim_robot.collect import SUCCESS_TAIL, Annotator, run_episode
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import sample_scenario

    assert CollectConfig(task="stack", out=tmp_path / "s.hdf5").tail == SUCCESS_TAIL["stack"] > 0
    assert CollectConfig(task="pick", out=tmp_path / "p.hdf5").tail == 0
    assert CollectConfig(task="pick", out=tmp_path / "p.hdf5", tail_steps=3).tail == 3
    with pytest.raises(ValueError, match="tail_steps"):
        CollectConfig(task="stack", out=tmp_path / "s.hdf5", tail_steps=-1)
    scenario = sample_scenario("stack", "train", 0)
    marked = scenario.marked
    env = SimEnv(render=True)
    try:
        annotator = Annotator(lambda prompts, sc: marked)
        cut, ok_cut = run_episode(env, scenario, annotator, marked, 150, record_actions=True)
        tail, ok_tail = run_episode(
            env, scenario, annotator, marked, 150, record_actions=True, tail_steps=5
        )
        still_stacked = env.success()
    finally:
        env.close()
    assert ok_cut and ok_tail and still_stacked
    assert len(tail) == len(cut) + 5
    # The same expert up to success (a reset leaves PyBullet's contacts a hair apart).
    np.testing.assert_allclose(tail.actions[: len(cut)], cut.actions, atol=0.01)
    assert cut.actions[-1, 7] == 0.0 and np.all(cut.actions[:-1, 7] == 1.0)  # one open frame
    assert np.all(tail.actions[len(cut) - 1 :, 7] == 0.0)  # and five more after it
    assert tail.attrs["success"]


def test_an_episode_that_never_succeeds_stops_at_max_steps() -> None:
    from civil.sim_robot.collect import Annotator, run_episode
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import sample_scenario

    scenario = sample_scenario("stack", "train", 0)
    env = SimEnv(render=False)
    try:
        episode, ok = run_episode(
            env,
            scenario,
            Annotator(lambda prompts, sc: scenario.marked),
            scenario.marked,
            4,
            record_actions=True,
            controller=lambda obs: np.zeros(8, np.float32) + np.eye(8, dtype=np.float32)[7],
            tail_steps=5,
        )
    finally:
        env.close()
    assert not ok and len(episode) == 4


def test_a_collection_resumed_on_a_complete_file_adds_nothing_and_keeps_the_file(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    """``civil-collect --append`` with the counts a file already holds (a reproduction
    resumed): nothing recorded, and the very file kept, so a folder that hard-links it
    still shares it."""
    import os
    import shutil

    from civil.sim_robot.collect import collect, packaged_grounder

    out, shared = tmp_path / "pick.hdf5", tmp_path / "shared.hdf5"
    shutil.copyfile(tiny_pick_dataset, out)
    os.link(out, shared)
    config = CollectConfig(task="pick", out=out, episodes=6, play=2, append=True, progress=False)
    report = collect(config, packaged_grounder())
    assert (report.demos, report.play, report.wanted) == (0, 0, 0)
    assert out.stat().st_ino == shared.stat().st_ino and out.stat().st_nlink == 2
    assert out.read_bytes() == tiny_pick_dataset.read_bytes()
    assert not out.with_name("pick.hdf5.parts").exists()


def test_a_second_collector_on_one_file_is_refused_while_the_first_writes(
    tmp_path: Path,
) -> None:
    """Two real civil-collect processes on one file: the second is refused with one line
    (before it loads any model), the first holds the lock until its file is finished,
    and its episodes are all there."""
    import fcntl
    import os
    import subprocess
    import sys
    import time

    from civil.dataset.format import Dataset, check

    out = tmp_path / "pick.hdf5"
    lock = tmp_path / "pick.hdf5.writer.lock"

    def civil_collect(*extra: str) -> list[str]:
        return [sys.executable, "-m", "civil.sim_robot.collect", "--task", "pick", "--out",
                str(out), "--episodes", "1", "--no-progress", *extra]  # fmt: skip

    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    # bench/reproduce.py holds a lock of its own on <out>.lock around civil-collect
    outer = (tmp_path / "pick.hdf5.lock").open("a")
    fcntl.flock(outer, fcntl.LOCK_EX)
    first = subprocess.Popen(
        civil_collect(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    try:
        deadline = time.monotonic() + 60
        while not (lock.exists() and lock.read_text() == str(first.pid)):
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline, "the first collector took no lock"
            time.sleep(0.05)
        second = subprocess.run(
            civil_collect("--append"), capture_output=True, text=True, env=env, timeout=120
        )
        still_writing = first.poll() is None
        assert second.returncode == 2, second.stderr
        # pybullet's own banner aside (its C library prints it on import)
        lines = [x for x in second.stderr.splitlines() if not x.startswith("pybullet build")]
        assert len(lines) == 1 and lines[0].startswith("civil-collect: "), second.stderr
        assert "is being written by another process" in lines[0]
        assert f"(pid {first.pid})" in lines[0]
        assert still_writing, "the first collector ended before the second was refused"
        _, stderr = first.communicate(timeout=600)
        assert first.returncode == 0, stderr
    finally:
        if first.poll() is None:
            first.kill()
        outer.close()
    assert not lock.exists() and check(out) == []
    with Dataset(out) as ds:
        assert len(ds.names()) == 1


def test_a_collection_records_the_hand_camera_s_mount(tiny_pick_dataset: Path) -> None:
    """The ego camera's mount travels with the data (and from there into the model's
    metadata), the one the simulator renders it from; the static camera has none."""
    from civil.dataset.format import Dataset
    from civil.sim_robot.world import hand_from_ego_camera

    with Dataset(tiny_pick_dataset) as ds:
        cams = ds.meta.cameras
    np.testing.assert_allclose(cams["ego"].hand_from_camera, hand_from_ego_camera())
    assert cams["static"].hand_from_camera is None
