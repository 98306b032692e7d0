"""The CIVIL networks: shapes for every method and encoder, masking, and what each loss learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from civil.trainer.config import METHODS, MethodSwitches, ModelConfig, RetiredSettingError, preset
from civil.trainer.images import masked
from civil.trainer.kinematics import FrankaKinematics
from civil.trainer.losses import explicit_loss
from civil.trainer.model import CivilModel, Policy, ResNet18, SmallCNN


def _images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, h, w, 3), generator=g, dtype=torch.uint8)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("encoder", ["small_cnn", "resnet18"])
def test_shapes_for_every_method_and_encoder(method: str, encoder: str) -> None:
    cfg = ModelConfig(encoder=encoder, static_size=(64, 64), ego_size=(48, 48), marker_dim=12)
    model = CivilModel(cfg, with_causal=MethodSwitches.of(method).phase2).eval()
    assert (model.causal is not None) == (method in ("civil", "implicit"))
    static, ego = _images(3, 200, 200), _images(3, 84, 84)
    ex, im, eg = model.run_encoders()(static, ego)
    assert (
        ex.shape == (3, 12)
        and im.shape == (3, cfg.static_implicit_dim)
        and eg.shape == (3, cfg.ego_dim)
    )
    t = cfg.window
    state = torch.randn(2, t, 8)
    action = model.act(
        state,
        torch.randn(2, t, 12),
        torch.randn(2, t, cfg.static_implicit_dim),
        torch.randn(2, t, cfg.ego_dim),
    )
    assert action.shape == (2, 8)


STRUCTURES = {
    "one explicit token": {},
    "one marker chosen by the implicit features": {"marker_dim": 12, "marker_select": True},
}


@pytest.mark.parametrize("structure", STRUCTURES)
def test_policy_is_block_causal_in_time(structure: str) -> None:
    cfg = ModelConfig(**STRUCTURES[structure])
    policy = Policy(cfg).eval()
    t = cfg.window
    dims = (
        policy.embed_state.in_features,
        cfg.explicit_input_dim,
        cfg.static_implicit_dim,
        cfg.ego_dim,
    )
    args = [torch.randn(1, t, d) for d in dims]
    # The last step's action depends on every step of the window...
    out = policy(*args)
    changed = [a.clone() for a in args]
    changed[0][:, 0] += 1.0
    assert not torch.allclose(policy(*changed), out)
    # ...and the mask lets step 0's tokens see only step 0.
    steps = torch.arange(t).repeat_interleave(policy.TOKENS)
    allowed = torch.isfinite(policy.mask)
    assert torch.equal(allowed, steps[None, :] <= steps[:, None])


def _two_markers(cfg: ModelConfig) -> tuple[torch.Tensor, ...]:
    """A window's random policy inputs with two markers, and its explicit input with the
    markers' readings (and relative positions) swapped."""
    t = cfg.window
    state = torch.randn(2, t, cfg.state_token_dim)
    explicit = torch.randn(2, t, cfg.explicit_input_dim)
    static, ego = torch.randn(2, t, cfg.static_implicit_dim), torch.randn(2, t, cfg.ego_dim)
    swapped = torch.cat(
        [explicit[..., 6:12], explicit[..., :6], explicit[..., 15:18], explicit[..., 12:15]], -1
    )
    return state, explicit, static, ego, swapped


def test_marker_select_feeds_the_chosen_markers_row_alone() -> None:
    """The gate starts at the mean of the markers; once it chooses one, the other's
    reading no longer reaches the action."""
    torch.manual_seed(0)
    cfg = ModelConfig(marker_dim=12, marker_select=True)
    policy = Policy(cfg).eval()
    assert policy.TOKENS == 4 and policy.embed_explicit.in_features == 6 + 3
    state, explicit, static, ego, swapped = _two_markers(cfg)
    out = policy(state, explicit, static, ego)
    torch.testing.assert_close(policy(state, swapped, static, ego), out, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # the implicit features' first number names the second marker
        policy.select.weight.zero_()
        policy.select.weight[1, 0] = 100.0
    static[..., 0] = 1.0
    chosen = policy(state, explicit, static, ego)
    other = explicit.clone()
    other[..., :6] += torch.randn(2, cfg.window, 6)
    other[..., 12:15] += torch.randn(2, cfg.window, 3)
    torch.testing.assert_close(policy(state, other, static, ego), chosen, atol=1e-5, rtol=1e-5)
    moved = explicit.clone()
    moved[..., 15:18] += 1.0
    assert not torch.allclose(policy(state, moved, static, ego), chosen, atol=1e-4)


def test_select_mixture_feeds_the_row_of_the_largest_weight() -> None:
    """At run time the mixture's explicit token is the row of the gate's largest weight,
    however little larger; on a tie (the gate at start) the mean of the rows."""
    torch.manual_seed(0)
    cfg = ModelConfig(marker_dim=12, marker_select=True)
    policy = Policy(cfg).eval()
    state, explicit, static, ego, swapped = _two_markers(cfg)
    out = policy(state, explicit, static, ego)
    torch.testing.assert_close(policy(state, swapped, static, ego), out, atol=1e-5, rtol=1e-5)
    with torch.no_grad():  # 0.55 on the first marker: a blend would still mix in the other
        policy.select.weight.zero_()
        policy.select.bias.copy_(torch.tensor([0.2, 0.0]) / cfg.select_gain)
    first = explicit.clone()
    first[..., 6:12], first[..., 15:18] = 0.0, 0.0
    chosen = policy(state, explicit, static, ego)
    torch.testing.assert_close(policy(state, first, static, ego), chosen, atol=1e-5, rtol=1e-5)
    alone = policy.act(state, policy.marker_rows(explicit)[:, :, 0], static, ego)
    torch.testing.assert_close(alone, chosen, atol=1e-5, rtol=1e-5)


def test_select_mixture_moves_the_gate_to_the_marker_that_predicts_the_action() -> None:
    """In training L_policy is the gate's weighted sum of each marker's own error, so the
    gate's gradient favours the marker whose row alone predicts the action better: the
    experts' errors, not how the action network uses a blend."""
    torch.manual_seed(0)
    cfg = ModelConfig(marker_dim=12, marker_select=True, dropout=0.0)
    model = CivilModel(cfg, with_causal=False).train()  # no dropout: one output per row
    t = cfg.window
    state = torch.randn(4, t, cfg.state_dim) * 0.1 + model.state_mean
    explicit = torch.randn(4, t, cfg.marker_dim)
    static, ego = torch.randn(4, t, cfg.static_implicit_dim), torch.randn(4, t, cfg.ego_dim)
    outs, weights = model.policy.each_marker(*model.policy_inputs(state, explicit), static, ego)
    assert outs.shape == (4, 2, Policy.OUT)
    torch.testing.assert_close(weights, torch.full((4, 2), 0.5))  # the gate at start
    target = outs[:, 0].detach()  # what the first marker's row alone gives
    err = model.policy_error(state, explicit, static, ego, target)
    alone = ((outs[:, 1].detach() - target) ** 2).mean(dim=-1)
    torch.testing.assert_close(err, 0.5 * alone, atol=1e-5, rtol=1e-5)
    err.sum().backward()
    bias = model.policy.select.bias.grad
    assert bias[0] < 0 < bias[1]  # descent raises the first marker's weight
    # Evaluated (validation, run time), the error is that of the chosen row's action.
    model.eval()
    pred = model.policy_forward(state, explicit, static, ego)
    torch.testing.assert_close(
        model.policy_error(state, explicit, static, ego, target),
        ((pred - target) ** 2).mean(dim=-1),
    )


def test_policy_structures_are_checked() -> None:
    with pytest.raises(ValueError, match="6 numbers per marker"):
        ModelConfig(marker_dim=8)
    with pytest.raises(ValueError, match="6 numbers per marker"):
        ModelConfig(marker_dim=8, marker_select=True)
    with pytest.raises(ValueError, match="select_gain must be a positive number"):
        ModelConfig(marker_dim=12, marker_select=True, select_gain=0.0)
    old = ModelConfig().to_dict()
    del old["marker_select"]  # from before the gate
    assert ModelConfig.from_dict(old) == ModelConfig()


def test_grasp_point_is_the_simulated_frankas() -> None:
    import pybullet as pb

    from civil.sim_robot.scene import Scene
    from civil.sim_robot.world import ARM_JOINTS, GRASP_LINK, World

    client = pb.connect(pb.DIRECT)
    try:
        world = World.create(client, Scene())
        q = np.random.default_rng(0).uniform(-2.5, 2.5, (40, 7))
        want = []
        for row in q:
            for j, qj in zip(ARM_JOINTS, row, strict=True):
                pb.resetJointState(world.robot, j, float(qj), physicsClientId=client)
            link = pb.getLinkState(
                world.robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=client
            )
            want.append(link[4])
    finally:
        pb.disconnect(client)
    got = FrankaKinematics()(torch.tensor(q, dtype=torch.float32)[None]).numpy()[0]
    np.testing.assert_allclose(got, np.asarray(want), atol=1e-5)


def test_state_token_sees_the_grasp_point() -> None:
    x = torch.randn(2, 5, 8)
    with_grasp = CivilModel(ModelConfig(), with_causal=False)
    assert with_grasp.normalise_state(x).shape == (2, 5, 11)
    np.testing.assert_allclose(
        with_grasp.normalise_state(x)[..., 8:].numpy(),
        FrankaKinematics()(x[..., :7]).numpy(),
        atol=1e-6,
    )


def test_paper_preset_is_the_papers_recipe() -> None:
    cfg = preset("paper", "civil")
    assert (
        cfg.model.encoder == "resnet18"
        and cfg.model.static_size == (200, 200)
        and cfg.model.ego_size == (84, 84)
    )
    assert (cfg.lr, cfg.lr_halving_epochs, cfg.epochs, cfg.batch_windows, cfg.val_fraction) == (
        1e-4,
        100,
        500,
        128,
        0.1,
    )
    assert cfg.model.token_dim == 128 and cfg.model.layers == 2 and cfg.model.history == 4


def test_bad_configs_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"ModelConfig\.encoder"):
        ModelConfig(encoder="vit")
    with pytest.raises(ValueError, match="method"):
        preset("fast", "dagger")
    with pytest.raises(ValueError, match="token_dim"):
        ModelConfig(token_dim=130, heads=4)


def test_pixels_outside_the_boxes_cannot_change_phase1_features() -> None:
    cfg = ModelConfig(static_size=(64, 64), ego_size=(48, 48))
    model = CivilModel(cfg, with_causal=True).eval()
    static, ego = _images(2, 200, 200), _images(2, 84, 84)
    smask = torch.zeros(2, 200, 200, dtype=torch.uint8)
    smask[:, 50:90, 60:100] = 1
    emask = torch.zeros(2, 84, 84, dtype=torch.uint8)
    emask[:, 10:30, 20:40] = 1
    other_s = torch.where(smask.bool()[..., None], static, _images(2, 200, 200, seed=5))
    other_e = torch.where(emask.bool()[..., None], ego, _images(2, 84, 84, seed=6))
    with torch.no_grad():
        a = model.encoders(masked(static, smask), masked(ego, emask))
        b = model.encoders(masked(other_s, smask), masked(other_e, emask))
        c = model.encoders(other_s, other_e)  # unmasked, as BC sees them
        d = model.encoders(static, ego)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert not torch.allclose(c[1], d[1])


def _bulb_scenes(n: int, rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray]:
    """Masked-looking scenes: two buttons anywhere, a 4 px bulb yellow (on) or grey (off)."""
    imgs = np.zeros((n, 96, 96, 3), np.uint8)
    on = rng.integers(0, 2, n).astype(bool)
    for i in range(n):
        for colour in ((30, 190, 50), (30, 50, 215)):
            x, y = rng.integers(8, 88, size=2)
            imgs[i, y - 5 : y + 5, x - 5 : x + 5] = colour
        imgs[i, 10:14, 80:84] = (230, 200, 30) if on[i] else (120, 120, 120)
    return torch.from_numpy(imgs), on


def test_the_pooled_features_move_with_a_small_objects_colour_from_initialisation() -> None:
    """Light's bulb moves the keypoints' positions by a fraction of a pixel: at
    initialisation what sees the keypoints alone (the explicit head) barely depends on it,
    so the policy's gradient could not find it (docs/RESULTS.md, eleventh round); the
    implicit head, which also sees the pooled average, does."""
    from civil.trainer.model import preprocess

    imgs, on = _bulb_scenes(64, np.random.default_rng(0))
    x = preprocess(imgs, (96, 96))
    for seed in range(3):
        torch.manual_seed(seed)
        # 32 explicit features from the keypoints, 32 implicit ones from both
        net = SmallCNN((32, 64, 64, 64), (2, 1, 2, 1), 32, 64, explicit_dim=32).train()
        with torch.no_grad():
            f = net(x).numpy()
        moved = np.abs(f[on].mean(0) - f[~on].mean(0))
        shift = {"keypoints": moved[:32].max(), "pooled": moved[32:].max()}
        assert shift["pooled"] > 20 * shift["keypoints"], shift


def test_models_saved_before_the_pooled_features_are_refused() -> None:
    """The structure without the pooled features is gone (docs/decisions.md): a config
    saved before the option existed trained without it, and is refused by name."""
    cfg = ModelConfig()
    old = cfg.to_dict()
    del old["select_gain"]  # saved before the research switches were retired
    assert ModelConfig.from_dict({**old, "pooled": True, "explicit_from_keypoints": True}) == cfg
    with pytest.raises(RetiredSettingError, match=r"model\.pooled"):
        ModelConfig.from_dict({**old, "explicit_from_keypoints": True})
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    small = ModelConfig(static_size=(64, 64), ego_size=(48, 48))
    head = CivilModel(small, with_causal=False).encoders.static.net.head[0]
    assert head.in_features == 128  # 32 keypoints' (x, y) and the 64 pooled channels


def test_the_explicit_features_see_the_keypoints_and_not_the_pooled_average() -> None:
    """Where a marked object is comes from the keypoints alone; how the image looks (the
    pooled average) reaches only the implicit features (docs/RESULTS.md, fourteenth round)."""
    small = dict(static_size=(64, 64), ego_size=(48, 48))
    cfg = ModelConfig(**small)
    torch.manual_seed(0)
    enc = CivilModel(cfg, with_causal=False).encoders.eval()
    static = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (4, 64, 64, 3), np.uint8))
    ego = torch.zeros((4, 48, 48, 3), dtype=torch.uint8)
    with torch.no_grad():
        explicit, implicit, _ = enc(static, ego)
        norm = enc.static.net.pool_norm
        norm.bias += 5.0  # the pooled average looks different; the keypoints are the same
        explicit2, implicit2, _ = enc(static, ego)
    assert explicit.shape == (4, cfg.marker_dim)
    assert torch.equal(explicit, explicit2)
    assert (implicit - implicit2).abs().max() > 1e-3
    old = cfg.to_dict()
    del old["select_gain"]
    old["pooled"] = True
    # saved before the split head: one head for both, a structure this version lacks
    with pytest.raises(RetiredSettingError, match=r"model\.explicit_from_keypoints"):
        ModelConfig.from_dict(old)
    net = CivilModel(cfg, with_causal=False).encoders.static.net
    assert net.explicit_head is not None and net.head[-1].out_features == 32
    with pytest.raises(ValueError, match="explicit_dim"):
        SmallCNN((32,), (2,), 8, 6, explicit_dim=6)


def _square_images(n: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Images with a red square at a random place; the 'marker' is its centre (px / 100)."""
    imgs = np.full((n, 96, 96, 3), 90, np.uint8)
    markers = np.zeros((n, 6), np.float32)
    for i in range(n):
        x, y = rng.integers(12, 84, size=2)
        imgs[i, y - 6 : y + 6, x - 6 : x + 6] = (220, 30, 30)
        markers[i, :2] = (x / 100.0, y / 100.0)
    return torch.from_numpy(imgs), torch.from_numpy(markers)


def test_explicit_features_regress_the_markers() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = ModelConfig(static_size=(64, 64), ego_size=(48, 48))
    model = CivilModel(cfg, with_causal=False)
    train_x, train_b = _square_images(256, rng)
    test_x, test_b = _square_images(64, rng)
    model.marker_mean.copy_(train_b.mean(0))
    model.marker_std.copy_(train_b.std(0).clamp_min(1e-3))
    opt = torch.optim.Adam(model.encoders.static.parameters(), lr=2e-3)
    ego = _images(32, 48, 48)
    for _ in range(30):  # held-out error 0.003 after 30 steps of 32 (seeds 0 and 1)
        idx = torch.from_numpy(rng.integers(0, 256, 32))
        ex, _, _ = model.encoders(train_x[idx], ego)
        loss = explicit_loss(model, ex, train_b[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        ex, _, _ = model.encoders(test_x, _images(64, 48, 48))
    err = explicit_loss(model, ex, test_b).item()
    # Normalised MSE on held-out images: from ~1 (predicting the mean) to a small fraction.
    assert err < 0.05, err
    # Unseen markers (NaN) are left out of the loss instead of poisoning it.
    b = test_b.clone()
    b[:32] = float("nan")
    assert torch.isfinite(explicit_loss(model, ex, b))


def test_causal_encoder_converges_to_the_masked_features() -> None:
    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    cfg = ModelConfig(static_size=(64, 64), ego_size=(48, 48))
    model = CivilModel(cfg, with_causal=True)
    x, _ = _square_images(32, rng)
    # Clutter outside the box the mask keeps.
    clutter = x.clone()
    clutter[:, :20, :, :] = torch.from_numpy(rng.integers(0, 255, (32, 20, 96, 3), dtype=np.uint8))
    mask = torch.ones(32, 96, 96, dtype=torch.uint8)
    mask[:, :20] = 0
    ego = _images(32, 48, 48)
    model.encoders.eval()
    with torch.no_grad():
        target = model.encoders(masked(clutter, mask), ego)
    model.causal.load_state_dict(model.encoders.state_dict())
    opt = torch.optim.Adam(model.causal.parameters(), lr=1e-3)

    def loss() -> torch.Tensor:
        got = model.causal(clutter, ego)
        return sum(torch.nn.functional.mse_loss(g, t) for g, t in zip(got, target, strict=True))

    start = loss().item()
    for _ in range(20):  # 0.010 of the start after 20 steps on 32 images (seeds 1, 2)
        value = loss()
        opt.zero_grad()
        value.backward()
        opt.step()
    assert loss().item() < 0.05 * start


def test_resnet18_takes_torchvision_names() -> None:
    net = ResNet18(out_dim=10)
    names = set(net.state_dict())
    for expected in (
        "conv1.weight",
        "bn1.running_mean",
        "layer1.0.conv1.weight",
        "layer2.0.downsample.0.weight",
        "layer4.1.bn2.bias",
        "fc.weight",
    ):
        assert expected in names
    donor = {
        k: torch.randn_like(v) if v.dtype.is_floating_point else v
        for k, v in ResNet18(out_dim=1000).state_dict().items()
    }
    assert net.load_torchvision(donor) == []
    assert torch.equal(net.state_dict()["layer3.1.conv2.weight"], donor["layer3.1.conv2.weight"])
