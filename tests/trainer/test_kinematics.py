"""The Franka's Jacobian and resolved-rate control inside the model, against PyBullet."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from civil.trainer.config import ModelConfig
from civil.trainer.kinematics import FrankaKinematics, spd_solve
from civil.trainer.model import RELATIVE_SCALE_M, CivilModel

HOME = torch.tensor([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def _tabletop_configs(n: int, seed: int) -> torch.Tensor:
    """Joint positions around the ready pose, where the tasks are worked."""
    g = torch.Generator().manual_seed(seed)
    return HOME + 0.4 * (2 * torch.rand(n, 7, generator=g) - 1)


def test_jacobian_is_pybullets() -> None:
    import pybullet as pb

    from civil.sim_robot.scene import Scene
    from civil.sim_robot.world import ARM_JOINTS, GRASP_LINK, World

    q = _tabletop_configs(20, 0)
    client = pb.connect(pb.DIRECT)
    try:
        world = World.create(client, Scene())
        movable = [
            j
            for j in range(pb.getNumJoints(world.robot, physicsClientId=client))
            if pb.getJointInfo(world.robot, j, physicsClientId=client)[2] != pb.JOINT_FIXED
        ]
        want = []
        for row in q.numpy().astype(float):
            for j, qj in zip(ARM_JOINTS, row, strict=True):
                pb.resetJointState(world.robot, j, float(qj), physicsClientId=client)
            full = [
                float(pb.getJointState(world.robot, j, physicsClientId=client)[0]) for j in movable
            ]
            lin, ang = pb.calculateJacobian(
                world.robot,
                GRASP_LINK,
                (0.0, 0.0, 0.0),
                full,
                [0.0] * len(full),
                [0.0] * len(full),
                physicsClientId=client,
            )
            cols = [movable.index(j) for j in ARM_JOINTS]
            want.append(np.vstack([np.asarray(lin)[:, cols], np.asarray(ang)[:, cols]]))
    finally:
        pb.disconnect(client)
    got = FrankaKinematics().jacobian(q).numpy()
    np.testing.assert_allclose(got, np.asarray(want), atol=1e-4)


def test_spd_solve_matches_a_linear_solver() -> None:
    g = torch.Generator().manual_seed(1)
    m = torch.randn(8, 6, 6, generator=g)
    a = m @ m.transpose(1, 2) + 0.1 * torch.eye(6)
    b = torch.randn(8, 6, generator=g)
    np.testing.assert_allclose(
        spd_solve(a, b).numpy(), torch.linalg.solve(a, b).numpy(), rtol=1e-3, atol=1e-4
    )


@settings(max_examples=40, deadline=None)
@given(
    v=st.lists(st.floats(-0.25, 0.25), min_size=3, max_size=3),
    w=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    seed=st.integers(0, 1000),
)
def test_resolved_rates_give_the_wanted_twist(v: list[float], w: list[float], seed: int) -> None:
    kin = FrankaKinematics()
    q = _tabletop_configs(1, seed)
    twist = torch.tensor([[*v, *w]])
    dq = kin.joint_velocities(q, twist, posture=_tabletop_configs(1, seed + 1))
    # Damping costs at most a few percent; the null-space pull does not disturb the hand.
    err = float(torch.linalg.norm(kin.twist(q, dq) - twist))
    assert err <= 0.02 * float(torch.linalg.norm(twist)) + 2e-3


def test_null_space_pull_moves_the_elbow_not_the_hand() -> None:
    kin = FrankaKinematics()
    q = _tabletop_configs(4, 3)
    dq = kin.joint_velocities(q, torch.zeros(4, 6), posture=HOME.expand(4, 7))
    assert float(dq.abs().max()) > 1e-3  # it moves...
    np.testing.assert_allclose(kin.twist(q, dq).numpy(), 0.0, atol=2e-3)  # ...the hand stays
    # ...and reduces the distance to the posture.
    assert float(((q + 0.01 * dq - HOME) ** 2).sum()) < float(((q - HOME) ** 2).sum())


def test_cartesian_model_acts_out_the_twist_it_predicts() -> None:
    """The policy's target for an action is its twist; acting on that target gives joint
    velocities with the same twist (up to the null-space motion the twist does not see)."""
    cfg = ModelConfig()
    model = CivilModel(cfg, with_causal=False).eval()
    model.twist_std.fill_(0.2)
    model.action_std.fill_(0.5)
    model.state_mean[:7] = HOME
    q = _tabletop_configs(3, 5)
    action = torch.cat([0.3 * torch.randn(3, 7), torch.ones(3, 1)], dim=1)
    state = torch.cat([q, torch.full((3, 1), 0.04)], dim=1)
    target = model.policy_target(state, action)
    assert target.shape == (3, 7)
    # act() with the policy replaced by the target it was trained to give
    model.policy_forward = lambda *args: target  # type: ignore[method-assign]
    window = state[:, None, :].expand(3, cfg.window, 8)
    out = model.act(window, *(torch.zeros(3, cfg.window, d) for d in (6, 32, 32)))
    kin = model.kinematics
    np.testing.assert_allclose(
        kin.twist(q, out[:, :7]).numpy(), kin.twist(q, action[:, :7]).numpy(), atol=2e-3
    )
    np.testing.assert_allclose(out[:, 7].numpy(), 1.0, atol=1e-6)


def test_relative_markers_are_the_block_seen_from_the_hand() -> None:
    cfg = ModelConfig()
    model = CivilModel(cfg, with_causal=False)
    pose = torch.eye(4)
    pose[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    pose[:3, 3] = torch.tensor([0.5, 0.0, 0.8])
    model.base_from_static.copy_(pose)
    model.marker_std.fill_(0.1)
    block_in_camera = torch.tensor([0.1, 0.2, 0.3])
    explicit = torch.cat([block_in_camera, torch.zeros(3)]) / 0.1  # normalised, mean 0
    state = torch.cat([HOME, torch.tensor([0.04])])
    out = model.explicit_input(explicit[None], state[None])
    block = pose[:3, :3] @ block_in_camera + pose[:3, 3]
    want = (block - model.kinematics(HOME[None])[0]) / RELATIVE_SCALE_M
    assert out.shape == (1, 9)
    np.testing.assert_allclose(out[0, 6:].numpy(), want.numpy(), atol=1e-5)


def test_kinematics_stay_float32_under_bfloat16_autocast() -> None:
    kin = FrankaKinematics()
    q = _tabletop_configs(50, 7)
    dq = torch.randn(50, 7, generator=torch.Generator().manual_seed(7))
    want = kin(q), kin.twist(q, dq)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = kin(q), kin.twist(q, dq)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == torch.float32
        np.testing.assert_allclose(g.numpy(), w.numpy(), atol=1e-6)
