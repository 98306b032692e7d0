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
