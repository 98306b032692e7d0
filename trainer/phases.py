"""The two CIVIL training phases, epoch by epoch.

Phase 1 (``civil.trainer.losses.Phase1``): f_psi and the policy, end to end for
``encoder_epochs`` (all epochs where that is 0). Then f_psi is frozen (its BatchNorm
statistics recomputed once over the frames it trained on), every training frame encoded
once per cached shift, and the policy trains on the cached features for the remaining
epochs: a step without images. The epoch kept is the best of those policy epochs (of all
epochs when every epoch is end to end).

Phase 2 (``civil.trainer.losses.Phase2``): the causal encoders, from f_psi, regress f_psi's
features of the masked images, computed once per frame and cached shift; each epoch's
causal encoders are validated through the frozen policy, and the best is kept.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from civil.trainer.data import chunked_batches, episode_frames, frame_batches
from civil.trainer.device import rank_and_world, shard, wrap
from civil.trainer.features import FeatureCache, encode
from civil.trainer.images import shift_offsets, shifted_images
from civil.trainer.losses import Phase1, Phase2, marked_play_frames
from civil.trainer.model import CivilModel
from civil.trainer.train import Run, TrainingError

NAN = float("nan")


def _optimiser(
    params: list[nn.Parameter], run: Run, epochs: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """AdamW and the learning-rate schedule of a phase of ``epochs`` epochs."""
    cfg = run.config
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.lr_schedule == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    elif cfg.lr_halving_epochs:
        sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_halving_epochs, gamma=0.5)
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _e: 1.0)
    return opt, sched


def _step(
    loss: torch.Tensor,
    opt: torch.optim.Optimizer,
    params: list[nn.Parameter],
    phase: int,
    epoch: int,
) -> None:
    if not torch.isfinite(loss):
        raise TrainingError(
            f"phase {phase} loss is {loss.item()} at epoch {epoch}: training diverged"
        )
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()


def phase1(model: CivilModel, run: Run) -> None:
    """f_psi and the policy; leaves the kept epoch's weights in ``model``."""
    cfg, sw = run.config, run.config.switches
    if model.causal is not None:  # unused until phase 2; DDP must not wait for its grads
        model.causal.requires_grad_(False)
    losses = Phase1(
        model,
        run.frames,
        sw.marker_loss,
        cfg.detach_explicit and sw.marker_loss,
        cfg.first_window_weight,
        run.reached(model) if cfg.select_target_weight else None,
        cfg.select_target_weight,
    )
    params = list(model.encoders.parameters()) + list(model.policy.parameters())
    opt, sched = _optimiser(params, run, cfg.epochs)
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    play = marked_play_frames(run.frames) if sw.marker_loss else np.zeros(0, np.int64)
    n_play = min(cfg.phase1_play_frames, len(play))
    trained_on = run.frames_of(run.train_eps)
    if n_play:  # precise BatchNorm reads what the encoders train on: play too
        trained_on = np.concatenate([trained_on, play])
    joint = cfg.encoder_epochs or cfg.epochs  # epochs that train the encoders
    start, best = run.resume(1, model, opt, sched, best)
    step = wrap(losses, run.device)
    cache = val = None
    for epoch in range(start, cfg.epochs):
        if epoch >= joint and cache is None:  # the encoders are done: their features, once
            cache, val = _freeze(model, run, trained_on)
            step = wrap(losses, run.device)  # DDP of the parameters that still train
        model.train()
        if cache is None:
            sums = _joint_epoch(step, run, epoch, opt, params, play, n_play)
            keeps = not cfg.policy_epochs
            if keeps:
                run.precise_norm(model.encoders, trained_on, sw.masked_phase1)
            val = run.encode_val(model.encoders, sw.masked_phase1)
        else:
            model.encoders.eval()  # frozen, BatchNorm statistics too
            sums = _policy_epoch(step, run, epoch, opt, params, cache)
            keeps = True
        sched.step()
        v = run.validation(model, val, sums[0])
        best = run.end_epoch(
            model,
            best,
            1,
            epoch,
            v,
            {"policy": sums[0], "explicit": sums[1]},
            opt,
            sched,
            keeps=keeps,
            train_policy=run.mean(sums[0]),
            train_explicit=run.mean(sums[1]),
            train_causal=NAN,
            train_policy_first=run.mean(sums[2]),
            val_causal=NAN,
        )
    model.load_state_dict(best[1])


def _freeze(
    model: CivilModel, run: Run, trained_on: np.ndarray
) -> tuple[FeatureCache, FeatureCache | None]:
    """Freeze f_psi after its end-to-end epochs: its BatchNorm statistics over the frames
    it trained on, then the cached features of the training and validation frames."""
    cfg, masked = run.config, run.config.switches.masked_phase1
    model.encoders.requires_grad_(False)
    run.precise_norm(model.encoders, trained_on, masked)
    cache = encode(
        model.encoders,
        run.frames,
        run.frames_of(run.train_eps),
        masked,
        run.device,
        cfg.feature_shifts,
        cfg.shift_px,
        cfg.seed,
    )
    return cache, run.encode_val(model.encoders, masked)


def _joint_epoch(
    step: nn.Module,
    run: Run,
    epoch: int,
    opt: torch.optim.Optimizer,
    params: list[nn.Parameter],
    play: np.ndarray,
    n_play: int,
) -> tuple[float, float, float]:
    """One end-to-end epoch; the mean L_policy, L_explicit and first-window MSE."""
    cfg = run.config
    rank, world = rank_and_world()
    batches = chunked_batches(
        run.frames, run.train_eps, cfg.model.history, cfg.batch_windows, cfg.chunk, run.rng
    )
    sums, firsts = np.zeros(2), []
    for batch in shard(batches, rank, world):
        extra = np.sort(run.rng.choice(play, n_play, replace=False)) if n_play else None
        shown = batch.frames if extra is None else np.concatenate([batch.frames, extra])
        offsets = (
            shift_offsets(len(shown), cfg.shift_px, run.rng),
            shift_offsets(len(shown), cfg.shift_px, run.rng),
        )
        s, e = shifted_images(run.frames, shown, cfg.switches.masked_phase1, cfg.shift_px, offsets)
        with run.device.autocast():
            l_policy, l_explicit, l_first = step(batch, s, e, extra)
        _step(l_policy + l_explicit, opt, params, 1, epoch)
        sums += (l_policy.item(), l_explicit.item())
        if torch.isfinite(l_first):
            firsts.append(l_first.item())
    n = max(1, len(batches) // world)
    return sums[0] / n, sums[1] / n, float(np.mean(firsts)) if firsts else NAN


def _policy_epoch(
    step: nn.Module,
    run: Run,
    epoch: int,
    opt: torch.optim.Optimizer,
    params: list[nn.Parameter],
    cache: FeatureCache,
) -> tuple[float, float, float]:
    """One epoch of the policy on cached features; the mean L_policy, NaN for L_explicit
    (the frozen encoders train nothing), and the first-window MSE."""
    cfg = run.config
    rank, world = rank_and_world()
    batches = chunked_batches(
        run.frames, run.train_eps, cfg.model.history, cfg.batch_windows, cfg.chunk, run.rng
    )
    total, firsts = 0.0, []
    for batch in shard(batches, rank, world):
        which = run.rng.integers(cache.shifts, size=len(batch.frames))
        with run.device.autocast():
            l_policy, _, l_first = step(batch, cached=cache.take(batch.frames, which))
        _step(l_policy, opt, params, 1, epoch)
        total += l_policy.item()
        if torch.isfinite(l_first):
            firsts.append(l_first.item())
    n = max(1, len(batches) // world)
    return total / n, NAN, float(np.mean(firsts)) if firsts else NAN


def phase2(model: CivilModel, run: Run) -> None:
    """The causal encoders, from f_psi; leaves the kept epoch's weights in ``model``."""
    cfg = run.config
    rank, world = rank_and_world()
    assert model.causal is not None
    model.causal.load_state_dict(model.encoders.state_dict())  # start from f_psi
    model.causal.requires_grad_(True)
    for p in list(model.encoders.parameters()) + list(model.policy.parameters()):
        p.requires_grad_(False)
    pool = np.concatenate([run.frames_of(run.train_eps), episode_frames(run.frames.play)])
    val_idx = run.frames_of(run.val_eps)
    # f_psi's features of the masked images: what the causal encoders learn to give.
    targets = encode(
        model.encoders, run.frames, pool, True, run.device, cfg.feature_shifts, cfg.shift_px,
        cfg.seed + 1,
    )  # fmt: skip
    val_targets = run.encode_val(model.encoders, True)
    losses = Phase2(model, cfg.switches.marker_loss)
    step = wrap(losses, run.device)
    params = list(model.causal.parameters())
    opt, sched = _optimiser(params, run, cfg.phase2_epochs)
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    start, best = run.resume(2, model, opt, sched, best)
    for epoch in range(start, cfg.phase2_epochs):
        model.train()
        model.encoders.eval()
        model.policy.eval()
        sums = np.zeros(2)
        batches = frame_batches(pool, cfg.batch_windows, run.rng)
        for idx in shard(batches, rank, world):
            which = run.rng.integers(targets.shifts, size=len(idx))
            s, e = shifted_images(run.frames, idx, False, cfg.shift_px, targets.offsets(idx, which))
            markers = run.frames.markers[torch.from_numpy(idx).to(run.device.torch)]
            with run.device.autocast():
                l_causal, l_explicit = step(s, e, targets.take(idx, which), markers)
            _step(l_causal + l_explicit, opt, params, 2, epoch)
            sums += (l_causal.item(), l_explicit.item())
        sched.step()
        sums = sums / max(1, len(batches) // world)
        run.precise_norm(model.causal, pool, False)
        val = run.encode_val(model.causal, False)
        val_causal = float(sums[0] + sums[1])  # no validation episodes: the training loss
        if val is not None and val_targets is not None:
            with torch.no_grad():
                markers = run.frames.markers[torch.from_numpy(val_idx).to(run.device.torch)]
                parts = losses.losses(val.take(val_idx), val_targets.take(val_idx), markers)
            val_causal = run.mean(float(sum(parts)))
        best = run.end_epoch(
            model,
            best,
            2,
            epoch,
            run.validation(model, val, float(sums[0])),
            {"causal": sums[0], "explicit": sums[1]},
            opt,
            sched,
            val_causal=val_causal,
            train_policy=NAN,
            train_explicit=run.mean(float(sums[1])),
            train_causal=run.mean(float(sums[0])),
            train_policy_first=NAN,
        )
    model.load_state_dict(best[1])
