"""Training on a small real dataset, the episode split, checkpoints, and DDP."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from civil.dataset.format import DatasetError
from civil.runtime.model_dir import verify
from civil.runtime.transport import free_endpoint
from civil.trainer.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from civil.trainer.config import RetiredSettingError, TrainConfig, preset
from civil.trainer.data import Normalisation, episode_frames, load_frames, split_episodes, windows
from civil.trainer.device import Device, native_bf16
from civil.trainer.features import encode
from civil.trainer.model import CivilModel
from civil.trainer.train import train

CPU = Device.resolve("cpu", bf16=False)


def tiny(
    method: str,
    epochs: int = 4,
    phase2: int = 2,
    precise_norm: bool = False,
    phase1_play_frames: int = 0,
    encoder_epochs: int = 0,
):
    """The fast preset on small images. Precise BatchNorm (a pass over the training
    frames before each validation, about a sixth of a tiny training) and phase 1's play
    frames (about a tenth) are off unless a test asks for them: the tests of each, and the
    short training, which runs the preset. Every phase-1 epoch trains end to end unless
    ``encoder_epochs`` says how many do (then the policy trains on cached features);
    features are cached under 2 shifts per frame, not the preset's 4."""
    cfg = preset(
        "fast",
        method,
        epochs=epochs,
        encoder_epochs=encoder_epochs,
        phase2_epochs=phase2,
        batch_windows=64,
        static_size=(48, 48),
        ego_size=(32, 32),
        seed=3,
        precise_norm=precise_norm,
        phase1_play_frames=phase1_play_frames,
        feature_shifts=2,
    )
    return cfg


def test_split_is_by_whole_episode() -> None:
    train_eps, val_eps = split_episodes(20, 0.1, seed=0)
    assert (
        len(val_eps) == 2
        and not set(train_eps) & set(val_eps)
        and sorted(train_eps + val_eps) == list(range(20))
    )
    assert split_episodes(20, 0.1, seed=0) == (train_eps, val_eps)
    assert split_episodes(3, 0.1, seed=0)[1]  # at least one validation episode


def test_windows_and_normalisation_come_from_the_training_episodes(tiny_pick_dataset: Path) -> None:
    frames = load_frames(tiny_pick_dataset)
    assert len(frames.episodes) == 6 and len(frames.play) == 2
    train_eps, val_eps = split_episodes(len(frames.episodes), 0.2, seed=0)
    rows = windows(frames, val_eps, history=4)
    spans = [range(s, s + t) for s, t in (frames.episodes[i] for i in val_eps)]
    for row in rows:  # every window lies inside one validation episode
        assert any(all(f in span for f in row) for span in spans)
    norm = Normalisation.fit(frames, train_eps)
    idx = np.concatenate([np.arange(s, s + t) for s, t in (frames.episodes[i] for i in train_eps)])
    np.testing.assert_allclose(
        norm.state_mean, frames.state[idx].numpy().mean(0), rtol=1e-5, atol=1e-6
    )
    assert np.isfinite(norm.marker_mean).all()


def test_a_subset_of_demos_and_play_is_the_first_episodes(tiny_pick_dataset: Path) -> None:
    whole = load_frames(tiny_pick_dataset)
    part = load_frames(tiny_pick_dataset, demos=3, play=1)
    assert len(part.episodes) == 3 and len(part.play) == 1
    n = sum(t for _, t in part.episodes)
    assert n == sum(t for _, t in whole.episodes[:3])
    assert torch.equal(part.state[:n], whole.state[:n])
    play_start = whole.play[0][0]
    assert torch.equal(part.state[n:], whole.state[play_start : play_start + part.play[0][1]])
    with pytest.raises(DatasetError, match="holds 6 demonstrations, 7 asked for"):
        load_frames(tiny_pick_dataset, demos=7)
    assert load_frames(tiny_pick_dataset, play=0).play == []
    assert len(load_frames(tiny_pick_dataset, demos=2, play=5).play) == 2  # all there are


def test_frames_resized_once_are_what_the_encoders_would_see(tiny_pick_dataset: Path) -> None:
    from civil.trainer.images import frame_images
    from civil.trainer.model import preprocess

    frames = load_frames(tiny_pick_dataset)
    small = frames.at_sizes((48, 40), (32, 36))
    assert small.static.shape[1:] == (48, 40, 3) and small.ego.shape[1:] == (32, 36, 3)
    assert small.static_mask.shape[1:] == (48, 40) and set(small.ego_mask.unique().tolist()) <= {
        0,
        1,
    }
    idx = np.arange(0, len(frames.state), 7)
    for use_mask in (False, True):
        for native, resized, hw in zip(
            frame_images(frames, idx, use_mask), frame_images(small, idx, use_mask),
            ((48, 40), (32, 36)), strict=True,
        ):  # fmt: skip
            diff = (preprocess(native, hw) - preprocess(resized, hw)).abs()
            if not use_mask:  # rounding to uint8: half a grey level
                assert diff.max() <= 1.01 / 255
            else:  # the masks' edges move by up to a pixel
                assert diff.mean() < 0.02
    assert frames.at_sizes(tuple(frames.static.shape[1:3]), (32, 36)).static is frames.static


@pytest.mark.parametrize("method", ["civil", "bc"])
def test_short_training_lowers_the_losses(tiny_pick_dataset: Path, method: str) -> None:
    play = preset("fast", method).phase1_play_frames
    result = train(
        tiny_pick_dataset,
        tiny(method, epochs=3, phase2=2, precise_norm=True, phase1_play_frames=play),
    )
    h = result.history
    p1 = [v for v, ph in zip(h["train_policy"], h["phase"], strict=True) if ph == 1]
    assert p1[-1] < p1[0]
    if method == "civil":
        ex = [v for v, ph in zip(h["train_explicit"], h["phase"], strict=True) if ph == 1]
        assert ex[-1] < ex[0]
        causal = [v for v, ph in zip(h["train_causal"], h["phase"], strict=True) if ph == 2]
        assert len(causal) == 2 and np.isfinite(causal).all()
    else:
        assert 2 not in h["phase"]
    assert result.meta["frame_rate_hz"] == 10.0 and result.meta["marker_dim"] == 6
    assert not set(result.train_episodes) & set(result.val_episodes)


def test_training_is_deterministic_with_a_seed(tiny_pick_dataset: Path) -> None:
    cfg = replace(tiny("bc", epochs=1), bf16=False)
    a = train(tiny_pick_dataset, cfg).history["train_policy"]
    b = train(tiny_pick_dataset, cfg).history["train_policy"]
    assert a == b


def test_checkpoint_round_trip_and_refusals(tiny_pick_dataset: Path, tmp_path: Path) -> None:
    cfg = replace(tiny("implicit", epochs=1, phase2=1), threads=1)
    threads = torch.get_num_threads()
    result = train(tiny_pick_dataset, cfg)
    assert torch.get_num_threads() == threads  # the caller's thread count is given back
    path = tmp_path / "model.pt"
    save_checkpoint(path, result.model, result.config, result.meta, result.history)
    ck = load_checkpoint(path)
    # bfloat16 only where the CPU has it natively; the checkpoint records what was used
    settled = replace(cfg, bf16=native_bf16(), device="cpu").settled_first_window_weight(1)
    assert ck.config == result.config == settled  # pick marks one object: weight 1
    assert ck.meta["method"] == "implicit" and len(ck.sha256) == 64
    static = torch.randint(0, 255, (2, 200, 200, 3), dtype=torch.uint8)
    ego = torch.randint(0, 255, (2, 84, 84, 3), dtype=torch.uint8)
    with torch.no_grad():
        for a, b in zip(
            ck.model.run_encoders()(static, ego),
            result.model.run_encoders()(static, ego),
            strict=True,
        ):
            torch.testing.assert_close(a, b)
    # A file that is not a checkpoint, a truncated one, and one that needs pickled code.
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a torch checkpoint"):
        load_checkpoint(junk)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError):
        load_checkpoint(cut)
    evil = tmp_path / "evil.pt"
    torch.save({"format": "civil-checkpoint", "obj": Path("/")}, evil)
    with pytest.raises(CheckpointError, match="pickled code"):
        load_checkpoint(evil)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(CheckpointError, match="not a civil checkpoint"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    # A config that does not describe the model is refused at save time.
    wrong = replace(cfg, model=replace(cfg.model, marker_dim=12))
    with pytest.raises(CheckpointError, match="does not describe the model"):
        save_checkpoint(tmp_path / "wrong.pt", result.model, wrong, result.meta, result.history)
    assert not (tmp_path / "wrong.pt").exists()


def test_civil_train_cli_writes_checkpoint_and_curves(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "m" / "model.pt"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "civil.trainer",
            str(tiny_pick_dataset),
            "--method",
            "explicit",
            "--out",
            str(out),
            "--epochs",
            "1",
            "--demos",
            "4",
            "--set",
            "train.chunk=2",
            "--set",
            "train.phase1_play_frames=5",
            "--set",  # a pass over the frames before each validation: its own tests
            "train.precise_norm=false",
            "--threads",  # one per xdist worker
            "1",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert out.is_file() and out.with_suffix(".png").stat().st_size > 1000
    ck = load_checkpoint(out)
    assert (ck.config.demos, ck.config.play, ck.config.chunk) == (4, 4, 2)
    assert ck.config.phase1_play_frames == 5
    assert ck.config.preset == "custom"  # --set changed the recipe
    assert sorted(ck.meta["train_episodes"] + ck.meta["val_episodes"]) == [0, 1, 2, 3]
    assert ck.meta["play_episodes"] == 2  # the file holds 2


def test_civil_train_refuses_a_missing_dataset_in_one_line(tmp_path: Path) -> None:
    out = tmp_path / "m" / "model.pt"
    bad = subprocess.run(
        [sys.executable, "-m", "civil.trainer", str(tmp_path / "nope.hdf5"), "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "no such dataset" in bad.stderr
    assert bad.stderr.count("\n") == 1, bad.stderr
    assert not out.exists()


def test_ddp_with_two_gloo_processes(tiny_pick_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            free_endpoint().rsplit(":", 1)[1],
            "-m",
            "civil.trainer",
            str(tiny_pick_dataset),
            "--method",
            "civil",
            "--out",
            str(out),
            "--epochs",
            "2",
            "--phase2-epochs",
            "1",
            "--set",  # one epoch end to end, one of the policy on cached features
            "train.encoder_epochs=1",
            "--set",  # a pass over the frames before each validation: its own tests
            "train.precise_norm=false",
            "--set",
            "train.phase1_play_frames=0",
            "--set",  # one cached shift per frame: fewer encoder passes to cache
            "train.feature_shifts=1",
            "--no-progress",
            "--threads",
            "1",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    ck = load_checkpoint(out)
    assert ck.meta["world_size"] == 2 and ck.config.method == "civil"
    assert ck.model.causal is not None
    assert (ck.config.epochs, ck.config.encoder_epochs) == (2, 1)
    assert ck.history["phase"] == [1, 1, 2] and np.isnan(ck.history["val_select"][0])


@pytest.mark.parametrize("detach", [False, True])
def test_detach_explicit_keeps_the_policy_loss_off_the_explicit_features(
    tiny_pick_dataset: Path, detach: bool
) -> None:
    from civil.trainer.data import chunked_batches
    from civil.trainer.losses import Phase1

    cfg = tiny("civil")
    frames = load_frames(tiny_pick_dataset)
    model = CivilModel(cfg.model, with_causal=False)
    batch = chunked_batches(frames, [0], cfg.model.history, 16, 16, np.random.default_rng(0))[0]
    idx = torch.from_numpy(batch.frames)
    static, ego = frames.static[idx], frames.ego[idx]
    l_policy, _, _ = Phase1(model, frames, True, detach, 1.0, None, 0.0)(batch, static, ego)
    l_policy.backward()
    net = model.encoders.static.net  # the explicit features have a head of their own
    implicit = net.head[-1].weight.grad
    explicit = net.explicit_head[-1].weight.grad
    assert implicit.abs().sum() > 0  # the implicit features learn from the policy either way
    assert (explicit is None or explicit.abs().sum() == 0) == detach


def test_the_first_window_weight_weighs_each_demonstrations_first_window(
    tiny_pick_dataset: Path,
) -> None:
    from civil.trainer.data import first_frames, make_batch
    from civil.trainer.losses import Phase1

    cfg = tiny("bc")
    frames = load_frames(tiny_pick_dataset)
    is_first = first_frames(frames)
    assert is_first.sum() == len(frames.episodes) and is_first[frames.episodes[1][0]]
    model = CivilModel(cfg.model, with_causal=False).eval()  # no dropout: the same twice
    rows = np.concatenate(
        [windows(frames, [0], cfg.model.history)[:6], windows(frames, [1], cfg.model.history)[:3]]
    )
    batch = make_batch(rows)  # two first windows among nine
    idx = torch.from_numpy(batch.frames)
    static, ego = frames.static[idx], frames.ego[idx]
    with torch.no_grad():
        plain, _, first = Phase1(model, frames, False, False, 1.0, None, 0.0)(batch, static, ego)
        heavy, _, first_again = Phase1(model, frames, False, False, 5.0, None, 0.0)(
            batch, static, ego
        )
    rest = (9 * plain - 2 * first) / 7  # the mean of the seven other windows
    assert float(first_again) == pytest.approx(float(first))
    assert float(heavy) == pytest.approx(float((7 * rest + 5 * 2 * first) / (7 + 5 * 2)), rel=1e-5)
    assert float(first) != pytest.approx(float(rest))  # else the weight could not show


def test_training_logs_the_first_windows_loss_and_refuses_a_bad_weight(
    tiny_pick_dataset: Path,
) -> None:
    h = train(tiny_pick_dataset, replace(tiny("bc", epochs=2), first_window_weight=10.0)).history
    assert len(h["train_policy_first"]) == 2 and np.isfinite(h["train_policy_first"]).all()
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="first_window_weight must be >= 0"):
            replace(tiny("bc"), first_window_weight=bad)


def test_a_first_window_weight_of_0_is_settled_by_how_many_objects_the_data_mark(
    tiny_pick_dataset: Path, tiny_light_dataset: Path
) -> None:
    """Pick marks one block: weight 1; light marks two lights, the first step chooses
    between them: CHOICE_FIRST_WINDOW_WEIGHT. The trained config records the number, for
    both methods alike; a weight given is kept."""
    from civil.trainer.config import CHOICE_FIRST_WINDOW_WEIGHT

    for method in ("civil", "bc"):
        auto = replace(tiny(method, epochs=1, phase2=0), first_window_weight=0.0)
        assert train(tiny_pick_dataset, auto).config.first_window_weight == 1.0
        light = train(tiny_light_dataset, auto).config.first_window_weight
        assert light == CHOICE_FIRST_WINDOW_WEIGHT
    given = replace(tiny("bc", epochs=1), first_window_weight=3.0)
    assert train(tiny_light_dataset, given).config.first_window_weight == 3.0


def test_validation_weighs_the_first_windows_as_training_does(tiny_pick_dataset: Path) -> None:
    from civil.trainer.validation import validate

    cfg = tiny("bc")
    frames = load_frames(tiny_pick_dataset)
    model = CivilModel(cfg.model, with_causal=False)
    episodes = [0, 1, 2]
    n = len(windows(frames, episodes, cfg.model.history))
    features = encode(model.encoders, frames, episode_frames(frames.episodes, episodes), False, CPU)
    plain, heavy = (validate(model, frames, episodes, features, first_weight=w) for w in (1.0, 5.0))
    assert plain.objective == pytest.approx(plain.action_mse)
    assert heavy.action_mse == pytest.approx(plain.action_mse)
    assert heavy.first_mse == pytest.approx(plain.first_mse)
    rest = (n * plain.action_mse - 3 * plain.first_mse) / (n - 3)  # three first windows
    assert heavy.objective == pytest.approx(
        ((n - 3) * rest + 5 * 3 * plain.first_mse) / (n - 3 + 5 * 3), rel=1e-6
    )
    assert plain.first_mse != pytest.approx(rest)  # else the weight could not show


def test_the_kept_epoch_is_the_one_with_the_best_weighted_validation(
    tiny_pick_dataset: Path,
) -> None:
    from civil.trainer.validation import validate

    cfg = replace(tiny("bc", epochs=4), first_window_weight=10.0, val_fraction=0.34, bf16=False)
    result = train(tiny_pick_dataset, cfg)
    h = result.history
    assert len(h["val_policy"]) == len(h["val_policy_first"]) == 4
    assert np.isfinite(h["val_policy_first"]).all()
    frames = load_frames(tiny_pick_dataset)
    m = result.model
    val = encode(
        m.encoders, frames, episode_frames(frames.episodes, result.val_episodes), False, CPU
    )
    again = validate(m, frames, result.val_episodes, val, 10.0)
    assert again.objective == pytest.approx(min(h["val_policy"]), rel=1e-5)
    kept = int(np.argmin(h["val_policy"]))
    assert again.action_mse == pytest.approx(h["val_action_mse"][kept], rel=1e-5)


def test_phase2_keeps_the_epoch_best_by_its_selection(tiny_pick_dataset: Path) -> None:
    from civil.trainer.losses import Phase2
    from civil.trainer.validation import validate

    cfg = replace(tiny("civil", epochs=1, phase2=3), val_fraction=0.34, bf16=False)
    result = train(tiny_pick_dataset, cfg)
    h = {k: np.asarray(v) for k, v in result.history.items()}
    p1, p2 = h["phase"] == 1, h["phase"] == 2
    assert p2.sum() == 3
    assert np.isnan(h["val_causal"][p1]).all() and np.isfinite(h["val_causal"][p2]).all()
    assert np.array_equal(h["val_select"][p1], h["val_policy"][p1])
    assert np.array_equal(h["val_select"][p2], h["val_policy"][p2])
    # The model kept is the phase-2 epoch with the lowest score, by both measures again.
    kept = int(np.flatnonzero(p2)[np.argmin(h["val_select"][p2])])
    frames = load_frames(tiny_pick_dataset)
    m = result.model
    val_frames = episode_frames(frames.episodes, result.val_episodes)
    got = encode(m.causal, frames, val_frames, False, CPU)  # unmasked images
    target = encode(m.encoders, frames, val_frames, True, CPU)  # f_psi on the masked ones
    markers = frames.markers[torch.from_numpy(val_frames)]
    with torch.no_grad():
        parts = Phase2(m, marker_loss=True).losses(
            got.take(val_frames), target.take(val_frames), markers
        )
    assert float(sum(parts)) == pytest.approx(h["val_causal"][kept], rel=1e-5)
    policy = validate(m, frames, result.val_episodes, got, result.config.first_window_weight)
    assert policy.objective == pytest.approx(h["val_policy"][kept], rel=1e-5)


def test_the_fast_preset_detaches_the_explicit_features_and_the_paper_preset_does_not() -> None:
    assert preset("fast", "civil").detach_explicit
    assert not preset("paper", "civil").detach_explicit


def test_a_phase1_batch_shows_eight_demonstrations_in_both_presets(tiny_pick_dataset: Path) -> None:
    """L_explicit needs many scenes per step: with 2 it did not fit two markers."""
    from civil.trainer.data import chunked_batches

    for name in ("fast", "paper"):
        cfg = preset(name, "civil")
        assert cfg.batch_windows // cfg.chunk == 8
    frames = load_frames(tiny_pick_dataset)
    starts = [s for s, _ in frames.episodes]
    episodes = list(range(len(starts)))
    cfg = preset("fast", "civil")

    def scenes_per_batch(chunk: int) -> list[int]:
        batches = chunked_batches(
            frames, episodes, cfg.model.history, cfg.batch_windows, chunk, np.random.default_rng(0)
        )
        return [len(set(np.searchsorted(starts, b.frames, "right") - 1)) for b in batches]

    assert max(scenes_per_batch(16)) <= 2
    assert np.mean(scenes_per_batch(cfg.chunk)) > 3


def test_a_task_with_two_marked_objects_trains_saves_and_exports(
    tiny_light_dataset: Path, tmp_path: Path
) -> None:
    """light marks both buttons (d_b = 12, the preset says 6): the checkpoint records the
    model as trained, so it loads and exports (here with a history other than the
    preset's, which the exported model carries to the runtime)."""
    data = tiny_light_dataset
    out = tmp_path / "light.pt"
    argv = [
        "--method",
        "civil",
        "--epochs",
        "1",
        "--phase2-epochs",
        "1",
        "--set",
        "model.history=2",
        # What the test is about needs no precise BatchNorm nor many cached shifts.
        "--set",
        "train.precise_norm=false",
        "--set",
        "train.feature_shifts=1",
        "--threads",
        "1",
    ]
    argv.append("--no-progress")
    r = subprocess.run(
        [sys.executable, "-m", "civil.trainer", str(data), "--out", str(out), *argv],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    ck = load_checkpoint(out)
    assert ck.config.model.marker_dim == ck.meta["marker_dim"] == 12
    assert ck.config.model.history == ck.model.cfg.history == 2
    exported = subprocess.run(
        [sys.executable, "-m", "civil.export.cli", str(out), "--out", str(tmp_path / "light")],
        capture_output=True,
        text=True,
    )
    assert exported.returncode == 0, exported.stderr[-2000:]
    assert (tmp_path / "light" / "policy.onnx").is_file()
    assert verify(tmp_path / "light")[0].history == 2


def test_causal_loss_is_the_papers_mean_squared_error() -> None:
    from civil.trainer.losses import causal_loss

    # Two features: one missed by 10, the other by 1. The paper's loss is all the large one's.
    var = torch.tensor([[100.0, 1.0]])
    target = torch.zeros(8, 2)
    got = target + var.sqrt()
    groups = (got, got, got), (target, target, target)
    torch.testing.assert_close(causal_loss(*groups), torch.tensor((100.0 + 1.0) / 2))
    small = target.clone()
    small[:, 1] = 1.0
    torch.testing.assert_close(causal_loss((small,), (target,)), torch.tensor(0.5))
    big = target.clone()
    big[:, 0] = 10.0
    torch.testing.assert_close(causal_loss((big,), (target,)), torch.tensor(50.0))


def test_precise_norm_gives_the_batchnorms_the_statistics_of_the_training_frames(
    tiny_pick_dataset: Path,
) -> None:
    from civil.trainer.images import masked
    from civil.trainer.model import preprocess
    from civil.trainer.validation import recalibrate_norms

    cfg = tiny("civil")
    frames = load_frames(tiny_pick_dataset)
    model = CivilModel(cfg.model, with_causal=True).train()
    norm = model.encoders.static.net.pool_norm
    norm.running_mean.fill_(5.0)  # stale statistics
    norm.running_var.fill_(7.0)
    idx = episode_frames(frames.episodes, [0, 1, 2])
    recalibrate_norms(model.encoders, frames, idx, True, CPU)
    assert model.encoders.training and norm.training and norm.momentum == 0.1
    t = torch.from_numpy(idx)
    with torch.no_grad():
        static = model.encoders.static
        images = masked(frames.static[t], frames.static_mask[t])
        f = static.net.body(preprocess(images, static.size))
    pooled = f.mean(dim=(2, 3))
    torch.testing.assert_close(norm.running_mean, pooled.mean(0), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(norm.running_var, pooled.var(0), rtol=0.05, atol=1e-6)

    def settled(result) -> bool:  # recomputing the statistics leaves them as they are
        m = result.model

        def stats() -> list[torch.Tensor]:
            return [b.clone() for n, b in m.encoders.named_buffers() if "running_" in n]

        before = stats()
        pool = episode_frames(frames.episodes, result.train_episodes)
        sample = np.random.default_rng(cfg.seed).permutation(pool)[:1024]
        use_mask = result.config.switches.masked_phase1
        trained_on = frames.at_sizes(m.cfg.static_size, m.cfg.ego_size)  # as the training
        recalibrate_norms(m.encoders, trained_on, sample, use_mask, CPU)
        after = stats()
        assert len(after) == 4  # both pooled norms' mean and variance
        return all(
            torch.allclose(a, b, rtol=1e-4, atol=1e-6) for a, b in zip(before, after, strict=True)
        )

    assert preset("fast", "bc").precise_norm and preset("paper", "bc").precise_norm
    base = replace(tiny("bc", epochs=2, precise_norm=True), bf16=False)
    assert settled(train(tiny_pick_dataset, base))
    lagging = train(tiny_pick_dataset, replace(base, precise_norm=False))
    assert not settled(lagging)  # the running averages lag
    old = lagging.config.to_dict()
    del old["precise_norm"]  # a checkpoint saved before the option: this version refuses it
    with pytest.raises(RetiredSettingError, match="before precise BatchNorm"):
        TrainConfig.from_dict(old)


def _civil_train(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "civil.trainer", *args], capture_output=True, text=True
    )


def test_phase2_from_keeps_phase1_and_trains_the_causal_encoders_anew(
    tiny_pick_dataset: Path, tmp_path: Path, capsys
) -> None:
    from civil.trainer.cli import main  # in-process: the subprocess is test_civil_train_cli's

    first, again = tmp_path / "first.pt", tmp_path / "again.pt"
    data = str(tiny_pick_dataset)
    common = ["--no-progress"]
    # --phase2-from takes these from the checkpoint
    fresh = [*common, "--set", "train.precise_norm=false", "--set", "train.phase1_play_frames=0"]
    fresh += ["--demos", "4"]
    assert main([data, "--out", str(first), "--epochs", "1", "--phase2-epochs", "0", *fresh]) == 0
    argv = [
        data,
        "--phase2-from",
        str(first),
        "--set",
        "train.feature_shifts=2",
        "--set",
        "train.batch_windows=16",
        "--phase2-epochs",
        "1",
        "--out",
        str(again),
        *common,
    ]
    assert main(argv) == 0
    a, b = load_checkpoint(first), load_checkpoint(again)
    assert b.config.feature_shifts == 2 and b.config.phase2_epochs == 1
    assert b.config.batch_windows == 16 and a.config.batch_windows == 32
    assert a.config.feature_shifts == 8 and a.config.precise_norm is False
    assert b.config.precise_norm is False and b.config.preset == a.config.preset == "custom"
    assert (
        b.config.epochs == a.config.epochs and b.meta["train_episodes"] == a.meta["train_episodes"]
    )
    sa, sb = a.model.state_dict(), b.model.state_dict()
    kept = [k for k in sa if not k.startswith("causal.")]
    assert kept and all(torch.equal(sa[k], sb[k]) for k in kept)  # f_psi, policy, statistics
    assert any(not torch.equal(sa[k], sb[k]) for k in sa if k.startswith("causal."))
    # The phase-1 row of the history is the first model's; phase 2 is new, 1 epoch.
    assert a.history["phase"] == [1] and b.history["phase"] == [1, 2]
    assert b.history["val_action_mse"][:1] == a.history["val_action_mse"]
    # What --phase2-from cannot do, each a one-line error.
    bc, bc_cfg = tmp_path / "bc.pt", preset("fast", "bc")  # untrained: refused by its method
    save_checkpoint(bc, CivilModel(bc_cfg.model, with_causal=False), bc_cfg, {}, {})
    capsys.readouterr()
    for extra, message in (
        (["--phase2-from", str(first), "--epochs", "5"], "--epochs cannot change it"),
        (["--phase2-from", str(first), "--seed", "4"], "trained with --seed 0"),
        (["--phase2-from", str(first), "--set", "train.lr=0.1"], "cannot change the checkpoint's"),
        (["--phase2-from", str(first), "--set", "model.history=2"], "only train.phase2_epochs"),
        (["--phase2-from", str(bc)], "method bc has no phase 2"),
        (["--phase2-from", str(tmp_path / "none.pt")], "no such file"),
    ):
        assert main([data, "--out", str(tmp_path / "x.pt"), *extra, *common]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "x.pt").exists()


def test_phase2_from_refuses_a_model_of_other_episodes(tiny_pick_dataset: Path) -> None:
    from civil.trainer.train import TrainingError

    cfg = replace(tiny("civil", epochs=1, phase2=0), demos=4, play=1)
    first = train(tiny_pick_dataset, cfg)
    ck = Checkpoint(first.model, first.config, first.meta, first.history)
    again = train(tiny_pick_dataset, replace(cfg, phase2_epochs=1), phase1_from=ck)
    assert again.history["phase"] == [1, 2]
    with pytest.raises(TrainingError, match="not trained on this dataset's episodes"):
        train(tiny_pick_dataset, replace(cfg, demos=5, phase2_epochs=1), phase1_from=ck)


@settings(max_examples=200, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=9),
    batch_windows=st.integers(1, 40),
    chunk=st.integers(1, 8),
    seed=st.integers(0, 2**16),
)
def test_every_batch_trains_a_batchnorm_and_every_window_comes_once(
    lengths: list[int], batch_windows: int, chunk: int, seed: int
) -> None:
    """A batch of one frame stops training ("Expected more than 1 value per channel"):
    a demonstration's first window alone is one frame repeated, and on 40 pick
    demonstrations one came last in an epoch of the fast preset."""
    from civil.trainer.data import chunked_batches, frame_batches

    starts = np.cumsum([0, *lengths[:-1]])
    frames = SimpleNamespace(episodes=list(zip(starts.tolist(), lengths, strict=True)))
    episodes = list(range(len(lengths)))
    rng = np.random.default_rng(seed)
    batches = chunked_batches(frames, episodes, 4, batch_windows, chunk, rng)
    if sum(lengths) > 1:
        assert all(len(b.frames) >= 2 for b in batches)
    every = np.concatenate([b.frames[b.windows] for b in batches])
    expected = windows(frames, episodes, 4)
    assert sorted(map(tuple, every.tolist())) == sorted(map(tuple, expected.tolist()))
    pool = np.arange(sum(lengths))
    shuffled = frame_batches(pool, batch_windows, rng)
    if len(pool) > 1:
        assert all(len(b) >= 2 for b in shuffled)
    assert sorted(np.concatenate(shuffled).tolist()) == pool.tolist()


def test_play_frames_in_phase1_add_to_l_explicit_and_leave_l_policy_alone(
    tiny_pick_dataset: Path,
) -> None:
    from civil.trainer.data import chunked_batches
    from civil.trainer.losses import Phase1, explicit_loss, marked_play_frames

    cfg = tiny("civil")
    frames = load_frames(tiny_pick_dataset)
    play = marked_play_frames(frames)
    assert len(play) and not torch.isnan(frames.markers[torch.from_numpy(play)]).any()
    model = CivilModel(cfg.model, with_causal=False).eval()  # batch-independent BatchNorm
    batch = chunked_batches(frames, [0], cfg.model.history, 16, 16, np.random.default_rng(0))[0]
    extra = play[:: max(1, len(play) // 8)]
    both = torch.from_numpy(np.concatenate([batch.frames, extra]))
    phase1 = Phase1(model, frames, True, False, 1.0, None, 0.0)
    with torch.no_grad():
        alone = phase1(batch, frames.static[batch.frames], frames.ego[batch.frames])
        mixed = phase1(batch, frames.static[both], frames.ego[both], extra)
        explicit = model.encoders(frames.static[both], frames.ego[both])[0]
        expected = explicit_loss(model, explicit, frames.markers[both])
    torch.testing.assert_close(mixed[0], alone[0])  # the policy sees the batch only
    torch.testing.assert_close(mixed[1], expected)  # L_explicit sees the play frames too
    assert not torch.isclose(mixed[1], alone[1])


@pytest.mark.parametrize("method", ["civil", "bc"])
def test_each_phase1_batch_shows_the_asked_play_frames_where_markers_train(
    tiny_pick_dataset: Path, monkeypatch: pytest.MonkeyPatch, method: str
) -> None:
    from civil.trainer import losses

    frames = load_frames(tiny_pick_dataset)
    play = set(losses.marked_play_frames(frames).tolist())
    played, sizes_match = [], []
    real = losses.Phase1.forward

    def spy(self, batch, static=None, ego=None, extra=None, cached=None):
        played.append(0 if extra is None else len(set(extra.tolist()) & play))
        sizes_match.append(len(static) == len(batch.frames) + (0 if extra is None else len(extra)))
        return real(self, batch, static, ego, extra, cached)

    monkeypatch.setattr(losses.Phase1, "forward", spy)
    train(tiny_pick_dataset, replace(tiny(method, epochs=1, phase2=0), phase1_play_frames=6))
    assert played and all(sizes_match)
    assert set(played) == ({6} if method == "civil" else {0})  # BC trains no markers
    with pytest.raises(ValueError, match="phase1_play_frames must be >= 0"):
        replace(tiny("civil"), phase1_play_frames=-1)
    assert preset("fast", method).phase1_play_frames == 24
    assert preset("paper", method).phase1_play_frames == 0  # the paper's phase 1
    old = tiny(method).to_dict()
    del old["phase1_play_frames"]  # a checkpoint saved before the option: refused
    with pytest.raises(RetiredSettingError, match="phase 1's play frames"):
        TrainConfig.from_dict(old)


def test_civil_train_passes_marker_select_to_the_model(tmp_path: Path, capsys) -> None:
    from civil.trainer.cli import main

    argv = [str(tmp_path / "d.hdf5"), "--out", str(tmp_path / "m.pt"), "--no-progress"]
    gate = ["--set", "model.marker_select=true"]
    assert main([*argv, *gate, "--set", "model.marker_tokens=true"]) == 2  # a retired structure
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "model.marker_tokens: no such setting" in err
    assert main([*argv, *gate]) == 2  # the structure is fine; the data is missing
    assert "no such dataset" in capsys.readouterr().err


def test_each_demonstration_reached_its_target_marker(tiny_light_dataset: Path) -> None:
    """The marker a demonstration reached (the marked object its grasp point came closest
    to) is the scenario's target on every demonstration; play frames have none."""
    import json

    from civil.dataset.format import Dataset
    from civil.trainer.losses import reached_markers

    frames = load_frames(tiny_light_dataset)
    cfg = replace(tiny("civil").model, marker_dim=frames.meta.marker_dim, marker_select=True)
    model = CivilModel(cfg, with_causal=False)
    Normalisation.fit(frames, list(range(len(frames.episodes)))).load_into(model)
    reached = reached_markers(model, frames)
    with Dataset(tiny_light_dataset) as ds:
        scenarios = [json.loads(ds.group(n).attrs["scenario"]) for n in ds.names()]
    targets = [s["marked"].index(s["target"]) for s in scenarios]
    assert sorted(set(targets)) == [0, 1]  # both buttons are targets somewhere
    for (start, length), target in zip(frames.episodes, targets, strict=True):
        assert (reached[start : start + length] == target).all()
    for start, length in frames.play:
        assert (reached[start : start + length] == -1).all()


def _leaning_gate(path: Path, **model: Any):
    """Light's frames, a tiny CIVIL model with the mixture gate leaning at random (so that
    its weights differ between windows), the reached markers, and a batch of 4 windows
    from each of 4 demonstrations with its images."""
    from civil.trainer.data import make_batch
    from civil.trainer.losses import reached_markers

    frames = load_frames(path)
    model_cfg = replace(
        tiny("civil").model, marker_dim=frames.meta.marker_dim, marker_select=True, **model
    )
    net = CivilModel(model_cfg, with_causal=False)
    Normalisation.fit(frames, [0, 1, 2]).load_into(net)
    with torch.no_grad():
        torch.nn.init.normal_(net.policy.select.weight, std=0.1)
    batch = make_batch(np.concatenate([windows(frames, [e], 2)[:4] for e in range(4)]))
    idx = torch.from_numpy(batch.frames)
    return frames, net, reached_markers(net, frames), batch, frames.static[idx], frames.ego[idx]


def test_the_gate_term_adds_its_cross_entropy_to_l_policy(tiny_light_dataset: Path) -> None:
    from civil.trainer.losses import Phase1, gate_loss

    frames, model, reached, batch, static, ego = _leaning_gate(tiny_light_dataset)
    model.eval()  # no dropout: the same twice
    with torch.no_grad():
        plain = Phase1(model, frames, True, False, 1.0, None, 0.0)(batch, static, ego)[0]
        taught = Phase1(model, frames, True, False, 1.0, reached, 2.0)(batch, static, ego)[0]
        _, implicit, ego_f = model.encoders(static, ego)
        at = torch.from_numpy(batch.windows[:, -1])
        gate = model.policy.selection(implicit[at], ego_f[at])
    expected = gate_loss(gate, reached[torch.from_numpy(batch.targets)])
    assert float(expected) > 0.1
    assert float(taught - plain) == pytest.approx(2.0 * float(expected), rel=1e-4)
    # Windows without a reached marker count for nothing; none at all gives 0, not NaN.
    none = torch.full((len(gate),), -1, dtype=torch.long)
    assert float(gate_loss(gate, none)) == 0.0


def test_the_gate_term_needs_a_gate_and_markers() -> None:
    gated = {"marker_dim": 12, "marker_select": True}
    with pytest.raises(
        ValueError, match=r"trains marker_select's gate; it needs model\.marker_select"
    ):
        preset("fast", "civil", marker_dim=12, marker_select=False, select_target_weight=1.0)
    with pytest.raises(ValueError, match="method bc trains none"):
        preset("fast", "bc", **gated, select_target_weight=1.0)
    with pytest.raises(ValueError, match="select_target_weight must be >= 0"):
        preset("fast", "civil", **gated, select_target_weight=-1.0)
    assert preset("fast", "explicit", **gated, select_target_weight=1.0).select_target_weight == 1.0


def test_the_fast_preset_teaches_the_gate_to_the_methods_that_train_markers() -> None:
    for method in ("civil", "explicit"):
        cfg = preset("fast", method, marker_dim=12)
        assert cfg.model.gated and cfg.select_target_weight == 1.0
        off = preset("fast", method, marker_dim=12, marker_select=False, select_target_weight=0.0)
        assert not off.model.gated
        assert off.select_target_weight == 0.0
    for method in ("bc", "implicit"):
        cfg = preset("fast", method, marker_dim=12)
        assert not cfg.model.marker_select and cfg.select_target_weight == 0.0
    paper = preset("paper", "civil", marker_dim=12)  # the paper's recipe has no gate
    assert not paper.model.marker_select and paper.select_target_weight == 0.0


def test_one_marker_has_no_gate_and_the_plain_policy() -> None:
    """On pick's one marker marker_select has nothing to choose: the policy is the plain
    one, parameter for parameter and output for output."""
    gated = preset("fast", "civil", marker_dim=6).model
    assert gated.marker_select and not gated.gated
    plain = replace(gated, marker_select=False)
    models = []
    for cfg in (gated, plain):
        torch.manual_seed(0)
        models.append(CivilModel(cfg, with_causal=False).eval())
    assert models[0].policy.select is None and not models[0].policy.mixture
    a, b = (m.state_dict() for m in models)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    torch.manual_seed(1)
    window = (
        torch.randn(2, 5, 8),
        torch.randn(2, 5, 6),
        torch.randn(2, 5, 32),
        torch.randn(2, 5, 32),
    )
    with torch.no_grad():
        assert torch.equal(models[0].act(*window), models[1].act(*window))
    models[0].train()  # and in training L_policy is the plain one's, not a mixture's
    target = torch.randn(2, 7)
    state, explicit, static, ego = window
    torch.manual_seed(2)
    err = models[0].policy_error(state, explicit, static, ego, target)
    models[1].train()
    torch.manual_seed(2)
    assert torch.equal(err, models[1].policy_error(state, explicit, static, ego, target))


def test_validation_reports_the_share_of_windows_where_the_gate_chose_the_reached_marker(
    tiny_light_dataset: Path,
) -> None:
    from civil.trainer.history import History
    from civil.trainer.losses import reached_markers
    from civil.trainer.validation import validate

    frames = load_frames(tiny_light_dataset)
    episodes = list(range(len(frames.episodes)))
    cfg = replace(tiny("civil").model, marker_dim=frames.meta.marker_dim, marker_select=True)
    model = CivilModel(cfg, with_causal=False)
    Normalisation.fit(frames, episodes).load_into(model)
    reached = reached_markers(model, frames)
    last = torch.from_numpy(windows(frames, episodes, cfg.history)[:, -1])
    on_first = float((reached[last] == 0).double().mean())
    assert 0.0 < on_first < 1.0  # both buttons are reached somewhere
    frame_idx = episode_frames(frames.episodes, episodes)
    features = encode(model.encoders, frames, frame_idx, False, CPU)
    shares = []
    for bias in ([1.0, -1.0], [-1.0, 1.0]):  # a gate that always picks the first, the second
        with torch.no_grad():
            model.policy.select.bias.copy_(torch.tensor(bias))
        v = validate(model, frames, episodes, features, 1.0, reached)
        shares.append(v.gate_accuracy)
    assert shares[0] == pytest.approx(on_first)
    assert shares[1] == pytest.approx(1.0 - on_first)
    without = validate(model, frames, episodes, features, 1.0)
    assert np.isnan(without.gate_accuracy) and np.isfinite(without.action_mse)
    ungated = CivilModel(replace(cfg, marker_select=False), with_causal=False)
    Normalisation.fit(frames, episodes).load_into(ungated)
    features = encode(ungated.encoders, frames, frame_idx, False, CPU)
    v = validate(ungated, frames, episodes, features, 1.0, reached)
    assert np.isnan(v.gate_accuracy)
    # A training with the gate records it per epoch; a history from before the column reads
    # NaN there, so an older state resumes.
    config = replace(tiny("civil", epochs=1, phase2=0), model=cfg, select_target_weight=1.0)
    h = train(tiny_light_dataset, config).history
    assert len(h["val_gate_accuracy"]) == 1 and 0.0 <= h["val_gate_accuracy"][0] <= 1.0
    old = {k: v for k, v in h.items() if k != "val_gate_accuracy"}
    again = History.from_dict(old)
    assert np.isnan(again.val_gate_accuracy).all() and again.epoch == h["epoch"]


def test_after_the_encoder_epochs_the_policy_trains_on_frozen_encoders(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    """One epoch end to end, then the encoders frozen (their BatchNorm statistics set once)
    and four epochs of the policy on their cached features; the kept epoch is one of those."""
    from civil.trainer.history import History
    from civil.trainer.state import load_state

    cfg = replace(tiny("civil", epochs=5, phase2=0, encoder_epochs=1), bf16=False)
    assert cfg.policy_epochs == 4
    state, after = tmp_path / "model.pt.state", []

    def record(_phase: str, _epoch: int, _total: int, _losses: dict) -> None:
        after.append(load_state(state).model)  # the weights as each epoch left them

    result = train(tiny_pick_dataset, cfg, progress=record, state=state)
    h = result.history
    assert h["phase"] == [1] * 5 and len(after) == 5
    assert np.isnan(h["val_select"][0]) and np.isfinite(h["val_select"][1:]).all()
    assert np.isfinite(h["val_policy"]).all()  # validated all the same
    assert np.isfinite(h["train_explicit"][0]) and np.isnan(h["train_explicit"][1:]).all()
    kept = History.from_dict(h).kept()
    assert kept >= 1 and h["val_select"][kept] == min(h["val_select"][1:])
    params = {n for n, _ in result.model.named_parameters()}
    encoder = [k for k in after[0] if k.startswith("encoders.")]
    weights = [k for k in encoder if k in params]
    stats = [k for k in encoder if "running_" in k]
    assert weights and stats
    for later in after[1:]:  # frozen after the end-to-end epoch...
        assert all(torch.equal(after[0][k], later[k]) for k in weights)
        assert all(torch.equal(after[1][k], later[k]) for k in stats)  # ...statistics too
    policy = [k for k in after[0] if k.startswith("policy.") and k in params]
    for a, b in itertools.pairwise(after[1:]):  # the policy trains in each of its epochs
        assert any(not torch.equal(a[k], b[k]) for k in policy)
    final = result.model.state_dict()  # the kept epoch's weights, encoders as frozen
    assert all(torch.equal(final[k], after[kept][k].cpu()) for k in final)
    assert h["train_policy"][-1] < h["train_policy"][1]  # the policy learns from the cache


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine with CUDA runs it")
def test_cuda_asked_for_where_there_is_none_is_one_line(tmp_path: Path, capsys) -> None:
    from civil.trainer.cli import main

    with pytest.raises(ValueError, match="device cuda: torch sees no CUDA device") as err:
        Device.resolve("cuda", bf16=False)
    assert "\n" not in str(err.value)
    out = tmp_path / "m.pt"
    assert main(["no-data.hdf5", "--out", str(out), "--device", "cuda", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "device cuda: torch sees no CUDA device" in err
    assert not out.exists()


def test_the_cpu_computes_bfloat16_only_where_it_is_native() -> None:
    for name in ("cpu", "auto") if not torch.cuda.is_available() else ("cpu",):
        asked = Device.resolve(name, bf16=True)
        assert asked.kind == "cpu" and asked.bf16 == native_bf16()
        assert ("bfloat16" in asked.describe()) == native_bf16()
        assert not Device.resolve(name, bf16=False).bf16


def test_civil_train_on_the_cpu_records_where_it_trained(
    tiny_pick_dataset: Path, tmp_path: Path, capsys
) -> None:
    from civil.trainer.cli import main

    out = tmp_path / "bc.pt"
    argv = [str(tiny_pick_dataset), "--method", "bc", "--out", str(out), "--device", "cpu"]
    argv += ["--epochs", "2", "--demos", "3", "--threads", "1", "--no-progress"]
    small = ["model.static_size=48,48", "model.ego_size=32,32", "train.precise_norm=false"]
    small += ["train.phase1_play_frames=0", "train.bf16=true", "train.feature_shifts=2"]
    small += ["train.encoder_epochs=1"]  # the device path of both kinds of epoch
    assert main([*argv, *(a for s in small for a in ("--set", s))]) == 0
    ck = load_checkpoint(out)
    assert ck.config.device == "cpu" and ck.config.preset == "custom"
    assert ck.config.bf16 == native_bf16()  # asked for; native only with AVX-512 or AMX
    assert ck.config.encoder_epochs == 1 and ck.config.feature_shifts == 2
    assert ck.meta["trained_on"].startswith("cpu (")
    assert ck.meta["trained_on"].endswith("bfloat16 autocast" if native_bf16() else "float32")
    assert ck.history["phase"] == [1, 1] and np.isnan(ck.history["val_select"][0])
    assert f"on {ck.meta['trained_on']}" in capsys.readouterr().out


def test_without_validation_episodes_each_phase_keeps_by_its_training_loss(
    tiny_pick_dataset: Path,
) -> None:
    """With no validation episodes (val_fraction 0) both kinds of phase-1 epoch and phase 2
    train, and the epoch kept is chosen by the training loss that stands in."""
    cfg = replace(tiny("civil", epochs=2, phase2=1, encoder_epochs=1), val_fraction=0.0)
    result = train(tiny_pick_dataset, replace(cfg, bf16=False, demos=3, play=1))
    h = result.history
    assert result.val_episodes == [] and h["phase"] == [1, 1, 2]
    assert np.isnan(h["val_select"][0])  # the end-to-end epoch before the policy's
    assert h["val_select"][1] == h["train_policy"][1]  # the training loss stands in
    assert h["val_select"][2] == h["train_causal"][2]
