"""The two CIVIL training phases.

Phase 1: the encoders f_psi see masked images y' (or unmasked ones, for BC and the
explicit-only ablation) and train with the policy: L = L_policy + L_explicit, where
L_explicit is the MSE between phi_explicit and the normalised marker readings on frames
where the marker was seen.

Phase 2: f_psi frozen; the causal encoders c_lambda learn from unmasked images to give
the features f_psi gives on masked ones: L_causal = ||f_psi(y') - c_lambda(y)||^2 (plus
L_explicit on their explicit part, as in the paper), over demonstrations and play data.
Two options change it (both off in the presets; RESULTS.md, sixth round): the standardised
L_causal, and L_match, the policy's output on the causal features against its output on
f_psi's. ``train(..., phase1_from=checkpoint)`` runs phase 2 alone on a trained model.
The checkpoint kept is the one with the lowest validation objective: the action MSE on the
validation episodes weighted as L_policy weighs it (a demonstration's first window by
``first_window_weight``; at 1, the plain action MSE), in phase 2 measured through the
causal encoders (what the robot will run), or with ``phase2_select="features"`` phase 2's
own losses on the validation episodes' frames.

Runs alone or under ``torchrun`` (DistributedDataParallel: gloo on CPUs, nccl on GPUs).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import time
from collections.abc import Callable
from dataclasses import astuple, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from civil.trainer.config import TrainConfig
from civil.trainer.data import (
    Batch,
    Frames,
    Normalisation,
    chunked_batches,
    episode_frames,
    first_frames,
    frame_batches,
    load_frames,
    make_batch,
    split_episodes,
    windows,
)
from civil.trainer.model import CivilModel, Encoders
from civil.trainer.state import TrainingState, load_state, save_state

if TYPE_CHECKING:
    from civil.trainer.checkpoint import Checkpoint

log = logging.getLogger(__name__)


class TrainingError(RuntimeError):
    """Training cannot go on (diverged, wrong data for the method, ...)."""


@dataclass
class History:
    epoch: list[int] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)
    train_policy: list[float] = field(default_factory=list)
    train_explicit: list[float] = field(default_factory=list)
    train_causal: list[float] = field(default_factory=list)
    train_policy_match: list[float] = field(default_factory=list)
    train_policy_first: list[float] = field(default_factory=list)  # demos' first windows
    val_action_mse: list[float] = field(default_factory=list)
    val_policy_first: list[float] = field(default_factory=list)  # validation demos' first windows
    val_policy: list[float] = field(default_factory=list)  # weighted as L_policy
    # Phase 2: L_causal + L_explicit on the validation episodes' frames (NaN in phase 1).
    val_causal: list[float] = field(default_factory=list)
    val_select: list[float] = field(default_factory=list)  # what the phase chose its epoch by
    # marker_select's gate: its choice's share of the validation windows whose
    # demonstration reached a marker (NaN without the gate or markers).
    val_gate_accuracy: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> History:
        """A recorded history; a column it lacks (one newer than the record) reads NaN."""
        rows = len(d.get("epoch", []))
        return cls(**{k: list(d.get(k, [float("nan")] * rows)) for k in cls.__dataclass_fields__})

    def add(self, **row: float) -> None:
        for k, v in row.items():
            getattr(self, k).append(v)

    def as_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in self.__dict__.items()}


# ---------------------------------------------------------------- image helpers


def shift(images: torch.Tensor, pad: int, rng: np.random.Generator) -> torch.Tensor:
    """Random-shift augmentation of uint8 (B, H, W, C) images by up to ``pad`` px."""
    if pad == 0:
        return images
    b, h, w, _ = images.shape
    x = F.pad(images.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    dx, dy = rng.integers(0, 2 * pad + 1, size=(2, b))
    out = torch.stack([x[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b)])
    return out.permute(0, 2, 3, 1).to(torch.uint8)


def masked(images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """y': pixels outside the task-relevant boxes set to zero."""
    return images * masks.unsqueeze(-1)


def _images(frames: Frames, idx: np.ndarray, use_mask: bool) -> tuple[torch.Tensor, torch.Tensor]:
    t = torch.from_numpy(idx)
    s, e = frames.static[t], frames.ego[t]
    if use_mask:
        s, e = masked(s, frames.static_mask[t]), masked(e, frames.ego_mask[t])
    return s, e


def _paired_images(
    frames: Frames, idx: np.ndarray, pad: int, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(static y, ego y, static y', ego y'), each camera's y and y' shifted alike so that
    they stay pixel-aligned."""
    out = []
    for raw, msk in zip(
        _images(frames, idx, use_mask=False), _images(frames, idx, use_mask=True), strict=True
    ):
        both = shift(torch.cat([raw, msk]), pad, np.random.default_rng(rng.integers(1 << 62)))
        out.append((both[: len(idx)], both[len(idx) :]))
    (s_raw, s_msk), (e_raw, e_msk) = out
    return s_raw, e_raw, s_msk, e_msk


def _autocast(enabled: bool) -> contextlib.AbstractContextManager:
    return torch.autocast("cpu", dtype=torch.bfloat16) if enabled else contextlib.nullcontext()


def native_bf16() -> bool:
    """Whether oneDNN computes bfloat16 on this CPU in hardware (AVX-512 or AMX on x86, the
    BF16 extension on ARM). Without it bfloat16 is emulated: a convolution's forward and
    backward pass took 15x as long as in float32 on a 2-core AVX2 CPU (docs/RESULTS.md)."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


# ---------------------------------------------------------------- losses as modules (for DDP)


def first_weighted(per_window: torch.Tensor, is_first: torch.Tensor, weight: float) -> torch.Tensor:
    """The mean of per-window errors with each demonstration's first window weighed
    ``weight`` and the others 1: how L_policy, and the validation objective, weigh them."""
    w = torch.where(is_first, weight, 1.0).to(per_window.dtype)
    return (per_window * w).sum() / w.sum()


class Phase1(nn.Module):
    """Encoders + policy; ``forward`` returns (L_policy, L_explicit, first-window MSE).

    The images are those of ``batch.frames``, then those of ``extra`` (frames for
    L_explicit alone: play, which has no actions); L_explicit is over both.

    L_policy weighs each window's squared error by ``first_weight`` where the window is a
    demonstration's first (``is_first``, per frame of the dataset) and by 1 elsewhere, over
    the sum of the weights. The third output is the unweighted MSE of the batch's first
    windows (NaN without one), detached, for the history.
    """

    def __init__(
        self,
        model: CivilModel,
        marker_loss: bool,
        detach_explicit: bool = False,
        is_first: np.ndarray | None = None,
        first_weight: float = 1.0,
        reached: torch.Tensor | None = None,
        gate_weight: float = 0.0,
        route: bool = False,
    ) -> None:
        super().__init__()
        self.model = model
        self.marker_loss = marker_loss
        self.detach_explicit = detach_explicit
        self.is_first = is_first
        self.first_weight = first_weight
        self.reached = reached
        self.gate_weight = gate_weight if reached is not None else 0.0  # no gate, no label
        self.route = route and reached is not None and model.policy.mixture

    def forward(
        self,
        static: torch.Tensor,
        ego: torch.Tensor,
        batch: Batch,
        frames: Frames,
        extra: np.ndarray | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m = self.model
        explicit_all, implicit, ego_f = m.encoders(static, ego)  # (F_b + extra, *)
        explicit = explicit_all[: len(batch.frames)]
        w = torch.from_numpy(batch.windows)
        state = frames.state[torch.from_numpy(batch.frames)][w]  # (B, T, 8)
        to_policy = explicit.detach() if self.detach_explicit else explicit
        last = torch.from_numpy(batch.targets)
        target = m.policy_target(frames.state[last], frames.actions[last])
        route = self.reached[last] if self.route else None
        per_window = m.policy_error(state, to_policy[w], implicit[w], ego_f[w], target, route)
        if self.is_first is None:
            first = torch.zeros_like(per_window, dtype=torch.bool)
        else:
            first = torch.from_numpy(self.is_first[batch.targets])
        l_policy = first_weighted(per_window, first, self.first_weight)
        if self.gate_weight:  # marker_select's gate, taught the marker each demo reached
            at = w[:, -1]
            gate = m.policy.selection(implicit[at], ego_f[at])
            l_policy = l_policy + self.gate_weight * gate_loss(gate, self.reached[last])
        l_first = (
            per_window[first].mean().detach()
            if first.any()
            else per_window.new_tensor(float("nan"))
        )
        seen = batch.frames if extra is None else np.concatenate([batch.frames, extra])
        l_explicit = explicit_loss(m, explicit_all, frames.markers[torch.from_numpy(seen)])
        return l_policy, l_explicit if self.marker_loss else l_explicit.detach() * 0, l_first


def reached_markers(model: CivilModel, frames: Frames) -> torch.Tensor:
    """(F,) per frame of each demonstration: the marker slot of the marked object that
    the grasp point came closest to over the demonstration (-1 on play frames and where no
    marker was ever seen): what select_target_weight teaches the gate."""
    out = torch.full((len(frames.state),), -1, dtype=torch.long)
    with torch.no_grad():
        for start, length in frames.episodes:
            rows = slice(start, start + length)
            at = model.marker_positions(frames.markers[rows].float())  # (L, m, 3), NaN unseen
            grasp = model.kinematics(frames.state[rows, :7].float())  # (L, 3)
            closest = torch.nan_to_num((at - grasp[:, None]).norm(dim=-1), nan=float("inf"))
            closest = closest.amin(dim=0)
            if torch.isfinite(closest).any():
                out[rows] = int(closest.argmin())
    return out


def gate_loss(gate: torch.Tensor, reached: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of marker_select's weights (B, m) against the reached slots (B,),
    over the windows that have one."""
    known = reached >= 0
    if not known.any():
        return gate.sum() * 0.0
    return F.nll_loss(gate[known].float().clamp_min(1e-8).log(), reached[known])


def marked_play_frames(frames: Frames) -> np.ndarray:
    """The play frames on which every marker was seen: where L_explicit has a target."""
    idx = episode_frames(frames.play)
    return idx[~torch.isnan(frames.markers[torch.from_numpy(idx)]).any(dim=1).numpy()]


def explicit_loss(m: CivilModel, explicit: torch.Tensor, markers: torch.Tensor) -> torch.Tensor:
    """MSE of phi_explicit against normalised markers, over frames where they were seen."""
    seen = ~torch.isnan(markers).any(dim=1)
    if not seen.any():
        return explicit.sum() * 0.0
    target = (markers[seen] - m.marker_mean) / m.marker_std
    return F.mse_loss(explicit[seen].float(), target)


class Phase2(nn.Module):
    """Causal encoders; ``forward`` returns (L_causal, L_explicit, L_match).

    ``scale`` (one tensor per feature group, or None) divides each feature's squared error
    by that feature's variance under f_psi: the standardised L_causal, in which a feature
    that varies little (a bulb of a few pixels) counts as much as one that varies a lot.

    L_match, where ``forward`` is given windows of demonstration frames: the squared
    difference between what the frozen policy outputs on the causal encoders' features of
    the unmasked images and on f_psi's of the masked ones. It asks the causal encoders for
    what the policy reads rather than for every feature alike; it needs no action labels.
    """

    def __init__(
        self,
        model: CivilModel,
        marker_loss: bool,
        scale: tuple[torch.Tensor, ...] | None = None,
    ) -> None:
        super().__init__()
        assert model.causal is not None
        self.causal: Encoders = model.causal
        self.model = model
        self.marker_loss = marker_loss
        self.scale = scale

    def forward(
        self,
        static: torch.Tensor,
        ego: torch.Tensor,
        target: tuple[torch.Tensor, ...],
        markers: torch.Tensor,
        match: tuple[torch.Tensor, ...] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        got = self.causal(static, ego)
        l_causal = causal_loss(got, target, self.scale)
        l_explicit = explicit_loss(self.model, got[0], markers)
        if not self.marker_loss:
            l_explicit = l_explicit.detach() * 0
        if match is None:
            return l_causal, l_explicit, l_causal.detach() * 0
        static_w, ego_w, want, windows, state = match
        feats = self.causal(static_w, ego_w)
        pred = self.model.policy_forward(state, *(f[windows] for f in feats))
        return l_causal, l_explicit, F.mse_loss(pred.float(), want)


def causal_loss(
    got: tuple[torch.Tensor, ...],
    target: tuple[torch.Tensor, ...],
    scale: tuple[torch.Tensor, ...] | None,
) -> torch.Tensor:
    """L_causal: the mean over the feature groups of each group's mean squared error, each
    feature's divided by ``scale`` (its variance) where given."""
    if scale is None:
        errors = [F.mse_loss(g.float(), t) for g, t in zip(got, target, strict=True)]
    else:
        errors = [
            ((g.float() - t) ** 2 / v).mean() for g, t, v in zip(got, target, scale, strict=True)
        ]
    return sum(errors) / len(errors)


@torch.no_grad()
def feature_variance(
    encoders: Encoders, frames: Frames, pool: np.ndarray, bf16: bool, rng: np.random.Generator
) -> tuple[torch.Tensor, ...]:
    """Per feature of each group, its variance under f_psi on masked images of (up to 2048
    frames of) the pool; floored at 1e-3 of the group's mean so that a constant feature
    does not blow the standardised loss up."""
    idx = np.sort(rng.choice(pool, min(len(pool), 2048), replace=False))
    parts = []
    for i in range(0, len(idx), 256):
        with _autocast(bf16):
            parts.append([f.float() for f in encoders(*_images(frames, idx[i : i + 256], True))])
    out = []
    for group in zip(*parts, strict=True):
        var = torch.cat(group).var(dim=0)
        out.append(var.clamp_min(1e-3 * float(var.mean()) + 1e-8))
    return tuple(out)


# ---------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    model: CivilModel
    config: TrainConfig  # as trained: marker_dim set from the dataset
    history: dict[str, list[float]]
    meta: dict[str, Any]
    train_episodes: list[int]
    val_episodes: list[int]
    seconds: float


def _dist() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _shard(items: list, rank: int, world: int) -> list:
    """This rank's share, the same count on every rank (DDP steps in lockstep)."""
    per = len(items) // world
    return items[rank * per : (rank + 1) * per] if world > 1 else items


def _wrap(module: nn.Module) -> nn.Module:
    _, world = _dist()
    if world == 1:
        return module
    return nn.parallel.DistributedDataParallel(module)


def _mean_across_ranks(value: float) -> float:
    _, world = _dist()
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item()) / world


@dataclass(frozen=True)
class Validation:
    """The policy's error on whole validation episodes (normalised units of what it
    predicts: joint velocities or twists)."""

    action_mse: float  # every window alike
    first_mse: float  # the demonstrations' first windows alone
    objective: float  # weighted as L_policy (first windows by first_weight): chooses the epoch
    gate_accuracy: float = float("nan")  # marker_select's argmax on the reached marker


@torch.no_grad()
def validate(
    model: CivilModel,
    frames: Frames,
    episodes: list[int],
    encoders: Encoders,
    use_mask: bool,
    bf16: bool,
    first_weight: float = 1.0,
    reached: torch.Tensor | None = None,
) -> Validation:
    """The action MSE on ``episodes``, all windows and first windows, and the objective
    L_policy trains (which equals the action MSE at a first-window weight of 1). With
    ``reached`` (see ``reached_markers``) and marker_select's gate, also the share of the
    windows with a reached marker whose gate, at the window's last step, puts its largest
    weight on that marker."""
    nan = float("nan")
    if not episodes:
        return Validation(nan, nan, nan)
    model.eval()
    rows = windows(frames, episodes, model.cfg.history)
    is_first = first_frames(frames)
    per_window = []
    first = []
    hits, labelled = 0, 0
    gated = reached is not None and model.policy.select is not None
    for i in range(0, len(rows), 256):
        batch = make_batch(rows[i : i + 256])
        s, e = _images(frames, batch.frames, use_mask)
        with _autocast(bf16):
            ex, im, eg = encoders(s, e)
        w = torch.from_numpy(batch.windows)
        state = frames.state[torch.from_numpy(batch.frames)][w]
        last = torch.from_numpy(batch.targets)
        target = model.policy_target(frames.state[last], frames.actions[last])
        per_window.append(
            model.policy_error(state, ex.float()[w], im.float()[w], eg.float()[w], target)
        )
        first.append(torch.from_numpy(is_first[batch.targets]))
        if gated:
            at, label = w[:, -1], reached[last]
            choice = model.policy.selection(im.float()[at], eg.float()[at]).argmax(dim=-1)
            known = label >= 0
            hits += int((choice[known] == label[known]).sum())
            labelled += int(known.sum())
    err, is_first_window = torch.cat(per_window).double(), torch.cat(first)
    return Validation(
        action_mse=float(err.mean()),
        first_mse=float(err[is_first_window].mean()) if is_first_window.any() else nan,
        objective=float(first_weighted(err, is_first_window, first_weight)),
        gate_accuracy=hits / labelled if labelled else nan,
    )


@torch.no_grad()
def phase2_loss(phase2: Phase2, frames: Frames, idx: np.ndarray, bf16: bool) -> float:
    """L_causal + L_explicit, as ``phase2`` trains them but without augmentation, on frames
    ``idx``: the causal encoders on the unmasked images against f_psi on the masked ones."""
    model = phase2.model
    model.eval()
    total = 0.0
    for part in np.array_split(idx, max(1, -(-len(idx) // 256))):
        s_raw, e_raw = _images(frames, part, use_mask=False)
        s_msk, e_msk = _images(frames, part, use_mask=True)
        with _autocast(bf16):
            target = tuple(t.float() for t in model.encoders(s_msk, e_msk))
            l_causal, l_explicit, _ = phase2(
                s_raw, e_raw, target, frames.markers[torch.from_numpy(part)]
            )
        total += float(l_causal + l_explicit) * len(part)
    return total / len(idx)


NORM_FRAMES = 1024  # frames a precise-BatchNorm pass reads (a fixed sample of the pool)


@torch.no_grad()
def recalibrate_norms(
    encoders: Encoders, frames: Frames, idx: np.ndarray, use_mask: bool, bf16: bool
) -> None:
    """Precise BatchNorm: every BatchNorm of ``encoders`` gets as running statistics the
    plain average of its batch statistics over the frames ``idx`` (random batches of up to
    256, in train mode), instead of the exponential average of the last training steps."""
    norms = [m for m in encoders.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not norms or len(idx) < 2:
        return
    was_training = encoders.training
    encoders.eval()
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the batches below
        m.train()
    for part in np.array_split(idx, -(-len(idx) // 256)):
        s, e = _images(frames, part, use_mask)
        with torch.no_grad(), _autocast(bf16):  # the statistics only; no graph to keep
            encoders(s, e)
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    encoders.train(was_training)


def train(
    data_path: Path,
    config: TrainConfig,
    progress: Callable[[str, int, int, dict[str, float]], None] | None = None,
    init_weights: dict[str, torch.Tensor] | None = None,
    phase1_from: Checkpoint | None = None,
    state: Path | None = None,
) -> TrainResult:
    """Train a model from a dataset; returns the best model by validation objective.

    With ``phase1_from`` (a checkpoint of a method with phase 2, trained on this dataset)
    phase 1 is taken from it as it stands and only the causal encoders are trained anew:
    a different phase 2 on the same f_psi and policy, in minutes instead of an hour.

    With ``state`` the training writes its state there after every epoch
    (``civil.trainer.state``) and, if a state is there already, goes on from it: it must
    be of this config (but for ``threads``) and these data. One process only.
    """
    threads = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        return _train(data_path, config, progress, init_weights, phase1_from, state)
    finally:
        torch.set_num_threads(threads)  # the caller's, as it was


def _train(
    data_path: Path,
    config: TrainConfig,
    progress: Callable[[str, int, int, dict[str, float]], None] | None,
    init_weights: dict[str, torch.Tensor] | None,
    phase1_from: Checkpoint | None,
    state: Path | None,
) -> TrainResult:
    t0 = time.perf_counter()
    rank, world = _dist()
    if state is not None and world > 1:
        raise TrainingError("a training state is kept for one process, not under torchrun")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, rank])
    if config.bf16 and not native_bf16():
        log.info("this CPU has no native bfloat16 (AVX-512, AMX): training in float32")
        config = replace(config, bf16=False)  # and the checkpoint says so
    frames = load_frames(data_path, config.demos, config.play)
    meta = frames.meta
    cfg = config.model
    if cfg.marker_dim != meta.marker_dim:
        cfg = replace(cfg, marker_dim=meta.marker_dim)
        config = replace(config, model=cfg)
    sw = config.switches
    train_eps, val_eps = split_episodes(len(frames.episodes), config.val_fraction, config.seed)
    history = History()
    data_id = _data_id(frames, train_eps, val_eps)
    resumed = _resumed(state, config, data_id)
    if resumed is not None:
        history = History.from_dict(resumed.history)
        rng.bit_generator.state = resumed.rng
        t0 -= resumed.seconds
    run = _Run(
        frames, train_eps, val_eps, config, rng, history, progress, t0, state, data_id, resumed
    )
    if phase1_from is not None:  # a resumed state's history holds phase 1's rows already
        rows = history if resumed is None else History()
        model = _phase1_of(phase1_from, config, meta.task, train_eps, rows)
    else:
        model = CivilModel(cfg, with_causal=sw.phase2)
        Normalisation.fit(frames, train_eps).load_into(model)
        if init_weights is not None:
            _load_torchvision(model, init_weights)
        if config.bf16:
            model = model.to(memory_format=torch.channels_last)
    if resumed is not None and resumed.phase == 2:
        model.load_state_dict(resumed.model)  # phase 1 was done
    elif phase1_from is None:
        _phase1(model, run)
    if sw.phase2 and config.phase2_epochs > 0:
        _phase2(model, run)
    model.eval()
    out_meta = {
        "task": meta.task,
        "frame_rate_hz": meta.frame_rate_hz,
        "cameras": {k: v.__dict__ for k, v in meta.cameras.items()},
        "camera_names": ["static", "ego"],
        "marker_dim": meta.marker_dim,
        "marked": list(meta.marked),
        "relevant": list(meta.relevant),
        "method": config.method,
        "history": cfg.history,
        "dataset": str(data_path),
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "play_episodes": len(frames.play),
        "world_size": world,
    }
    if phase1_from is not None:  # phase 2 may have seen more play than phase 1 did
        out_meta["phase1"] = {
            k: phase1_from.meta.get(k) for k in ("dataset", "play_episodes", "world_size")
        }
    return TrainResult(
        model, config, history.as_dict(), out_meta, train_eps, val_eps, time.perf_counter() - t0
    )


def _data_id(frames: Frames, train_eps: list[int], val_eps: list[int]) -> dict[str, Any]:
    """What a training state must have been trained on to be continued on ``frames``."""
    return {
        "task": frames.meta.task,
        "episodes": [list(e) for e in frames.episodes],
        "play": [list(e) for e in frames.play],
        "train_episodes": list(train_eps),
        "val_episodes": list(val_eps),
        "state_sum": float(frames.state.double().sum()),
    }


def _resumed(
    path: Path | None, config: TrainConfig, data_id: dict[str, Any]
) -> TrainingState | None:
    """The state at ``path`` to go on from (None: none there), refused unless it is of
    ``config`` and these data."""
    if path is None or not Path(path).exists():
        return None
    s = load_state(path)
    if replace(s.config, threads=config.threads) != config:
        raise TrainingError(
            f"{path}: the training state is of another recipe than this command's; "
            "give the same options or delete it"
        )
    if s.data != data_id:
        raise TrainingError(
            f"{path}: the training state was trained on other data or another split; "
            "delete it to train on these"
        )
    log.info("going on from %s: phase %d, epoch %d done", path, s.phase, s.epoch)
    return s


@dataclass
class _Run:
    """What both phases of one training share."""

    frames: Frames
    train_eps: list[int]
    val_eps: list[int]
    config: TrainConfig
    rng: np.random.Generator
    history: History
    progress: Callable[[str, int, int, dict[str, float]], None] | None
    t0: float
    state: Path | None = None  # where the state is written after every epoch
    data_id: dict[str, Any] = field(default_factory=dict)
    resumed: TrainingState | None = None  # the state this training went on from
    _reached: torch.Tensor | None = field(default=None, init=False, repr=False)

    def reached(self, model: CivilModel) -> torch.Tensor | None:
        """``reached_markers`` of the frames (computed once) where ``model`` has marker_select's
        gate and the method trains markers; None elsewhere."""
        if model.policy.select is None or not self.config.switches.marker_loss:
            return None
        if self._reached is None:
            self._reached = reached_markers(model, self.frames)
        return self._reached

    def resume(
        self,
        phase: int,
        model: CivilModel,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        best: tuple[float, dict],
    ) -> tuple[int, tuple[float, dict]]:
        """The first epoch of ``phase`` to train and the best so far; a resumed state of
        this phase is loaded into the model, the optimiser and the schedule."""
        s = self.resumed
        if s is None or s.phase != phase:
            return 0, best
        model.load_state_dict(s.model)
        opt.load_state_dict(s.optimizer)
        sched.load_state_dict(s.scheduler)
        torch.set_rng_state(s.torch_rng)
        return s.epoch + 1, (s.best_score, s.best)

    def save(
        self,
        phase: int,
        epoch: int,
        model: CivilModel,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        best: tuple[float, dict],
    ) -> None:
        if self.state is None:
            return
        save_state(
            self.state,
            TrainingState(
                phase=phase,
                epoch=epoch,
                config=self.config,
                data=self.data_id,
                model=model.state_dict(),
                optimizer=opt.state_dict(),
                scheduler=sched.state_dict(),
                best_score=best[0],
                best=best[1],
                history=self.history.as_dict(),
                rng=self.rng.bit_generator.state,
                torch_rng=torch.get_rng_state(),
                seconds=time.perf_counter() - self.t0,
            ),
        )

    def validation(
        self,
        model: CivilModel,
        encoders: Encoders,
        use_mask: bool,
        fallback: float,
        norm_frames: np.ndarray | None,
    ) -> Validation:
        """The validation errors through ``encoders``; without validation episodes, the
        epoch's training loss (``fallback``) stands in for the action MSE and objective.
        With ``norm_frames`` (see ``norm_sample``) the encoders' BatchNorm statistics are
        first recomputed on those frames."""
        if norm_frames is not None:
            recalibrate_norms(encoders, self.frames, norm_frames, use_mask, self.config.bf16)
        if not self.val_eps:
            return Validation(fallback, float("nan"), fallback)
        v = validate(
            model,
            self.frames,
            self.val_eps,
            encoders,
            use_mask,
            self.config.bf16,
            self.config.first_window_weight,
            self.reached(model),
        )
        return Validation(*(_mean_across_ranks(x) for x in astuple(v)))

    def norm_sample(self, pool: np.ndarray) -> np.ndarray | None:
        """The fixed sample of ``pool`` (the frames a phase trains on) that precise BatchNorm
        reads before every validation of the phase; None without ``precise_norm``."""
        if not self.config.precise_norm:
            return None
        return np.random.default_rng(self.config.seed).permutation(pool)[:NORM_FRAMES]

    def end_epoch(
        self,
        model: CivilModel,
        best: tuple[float, dict],
        phase: int,
        epoch: int,
        val: Validation,
        shown: dict[str, float],
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        val_causal: float = float("nan"),
        select: float | None = None,
        **losses: float,
    ) -> tuple[float, dict]:
        """Record an epoch, write the training state, report it, and return the best
        (score, state_dict) so far: the score is ``select`` where given, else the
        validation objective."""
        first = 0 if phase == 1 else self.config.epochs
        score = val.objective if select is None else select
        self.history.add(
            epoch=first + epoch,
            phase=phase,
            val_action_mse=val.action_mse,
            val_policy_first=val.first_mse,
            val_policy=val.objective,
            val_causal=val_causal,
            val_select=score,
            val_gate_accuracy=val.gate_accuracy,
            seconds=time.perf_counter() - self.t0,
            **losses,
        )
        if score < best[0]:
            best = (score, copy.deepcopy(model.state_dict()))
        self.save(phase, epoch, model, opt, sched, best)
        if self.progress:
            total = self.config.epochs if phase == 1 else self.config.phase2_epochs
            self.progress(f"phase {phase}", epoch, total, {**shown, "val": val.action_mse})
        return best


def _load_torchvision(model: CivilModel, init_weights: dict[str, torch.Tensor]) -> None:
    if model.cfg.encoder != "resnet18":
        raise TrainingError("--init-weights needs the resnet18 encoder (the paper preset)")
    for enc in (model.encoders.static, model.encoders.ego):
        missing = enc.net.load_torchvision(init_weights)
        if missing:
            raise TrainingError(
                f"--init-weights is not a torchvision ResNet-18 state_dict: missing {missing[:3]}"
            )


def _phase1_of(
    ck: Checkpoint, config: TrainConfig, task: str, train_eps: list[int], history: History
) -> CivilModel:
    """The model of ``ck`` with its phase 1 (f_psi, the policy, the normalisation) kept,
    refused unless it was trained the way ``config`` says on this dataset's episodes."""
    if not config.switches.phase2:
        raise TrainingError(f"method {config.method} has no phase 2 to train anew")
    if ck.config.method != config.method or ck.config.model != config.model:
        raise TrainingError(
            f"the checkpoint is a {ck.config.method} model of another shape than this "
            f"{config.method} config asks for"
        )
    if ck.meta.get("task") != task or ck.meta.get("train_episodes") != train_eps:
        raise TrainingError(
            "the checkpoint was not trained on this dataset's episodes "
            f"(task {ck.meta.get('task')!r}, not {task!r}, or another split)"
        )
    recorded = History.from_dict(ck.history)  # an older checkpoint's missing columns: NaN
    for k, column in recorded.__dict__.items():
        getattr(history, k).extend(
            x for x, ph in zip(column, recorded.phase, strict=True) if ph == 1
        )
    model = ck.model
    if config.bf16:
        model = model.to(memory_format=torch.channels_last)
    return model


def _phase1(model: CivilModel, run: _Run) -> None:
    """f_psi and the policy; leaves the best epoch's weights in ``model``."""
    rank, world = _dist()
    sw, cfg = run.config.switches, model.cfg
    if model.causal is not None:  # unused until phase 2; DDP must not wait for its grads
        model.causal.requires_grad_(False)
    phase1 = _wrap(
        Phase1(
            model,
            sw.marker_loss,
            run.config.detach_explicit and sw.marker_loss,
            first_frames(run.frames),
            run.config.first_window_weight,
            run.reached(model) if run.config.select_target_weight else None,
            run.config.select_target_weight,
            run.config.route_by_label,
        )
    )
    params = list(model.encoders.parameters()) + list(model.policy.parameters())
    opt = torch.optim.AdamW(params, lr=run.config.lr, weight_decay=run.config.weight_decay)
    sched = _schedule(opt, run.config)
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    play = marked_play_frames(run.frames) if sw.marker_loss else np.zeros(0, np.int64)
    n_play = min(run.config.phase1_play_frames, len(play))
    trained_on = episode_frames(run.frames.episodes, run.train_eps)
    if n_play:  # precise BatchNorm reads what the encoders train on: play too
        trained_on = np.concatenate([trained_on, play])
    norm_frames = run.norm_sample(trained_on)
    start, best = run.resume(1, model, opt, sched, best)
    for epoch in range(start, run.config.epochs):
        model.train()
        batches = _shard(
            chunked_batches(
                run.frames,
                run.train_eps,
                cfg.history,
                run.config.batch_windows,
                run.config.chunk,
                run.rng,
            ),
            rank,
            world,
        )
        sums, firsts = np.zeros(2), []
        for batch in batches:
            extra = np.sort(run.rng.choice(play, n_play, replace=False)) if n_play else None
            shown = batch.frames if extra is None else np.concatenate([batch.frames, extra])
            s, e = _images(run.frames, shown, sw.masked_phase1)
            s, e = shift(s, run.config.shift_px, run.rng), shift(e, run.config.shift_px, run.rng)
            with _autocast(run.config.bf16):
                l_policy, l_explicit, l_first = phase1(s, e, batch, run.frames, extra)
            loss = l_policy + l_explicit
            if not torch.isfinite(loss):
                raise TrainingError(
                    f"phase 1 loss is {loss.item()} at epoch {epoch}: training diverged"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            sums += (l_policy.item(), l_explicit.item())
            if torch.isfinite(l_first):
                firsts.append(l_first.item())
        sched.step()
        sums = sums / max(1, len(batches))
        val = run.validation(model, model.encoders, sw.masked_phase1, float(sums[0]), norm_frames)
        best = run.end_epoch(
            model,
            best,
            1,
            epoch,
            val,
            {"policy": sums[0], "explicit": sums[1]},
            opt,
            sched,
            train_policy=_mean_across_ranks(float(sums[0])),
            train_explicit=_mean_across_ranks(float(sums[1])),
            train_causal=float("nan"),
            train_policy_match=float("nan"),
            train_policy_first=_mean_across_ranks(
                float(np.mean(firsts)) if firsts else float("nan")
            ),
        )
    model.load_state_dict(best[1])


def _phase2(model: CivilModel, run: _Run) -> None:
    """The causal encoders, from f_psi; leaves the best epoch's weights in ``model``."""
    rank, world = _dist()
    assert model.causal is not None
    model.causal.load_state_dict(model.encoders.state_dict())  # start from f_psi
    model.causal.requires_grad_(True)
    for p in list(model.encoders.parameters()) + list(model.policy.parameters()):
        p.requires_grad_(False)
    pool = np.concatenate(
        [episode_frames(run.frames.episodes, run.train_eps), episode_frames(run.frames.play)]
    )
    model.encoders.eval()
    scale = (
        feature_variance(
            model.encoders, run.frames, pool, run.config.bf16, np.random.default_rng(0)
        )
        if run.config.causal_loss == "standardised"
        else None
    )
    losses = Phase2(model, run.config.switches.marker_loss, scale)
    phase2 = _wrap(losses)
    opt = torch.optim.AdamW(
        model.causal.parameters(), lr=run.config.lr, weight_decay=run.config.weight_decay
    )
    sched = _schedule(opt, run.config)
    best = (float("inf"), copy.deepcopy(model.state_dict()))
    norm_frames = run.norm_sample(pool)
    val_frames = episode_frames(run.frames.episodes, run.val_eps)
    start, best = run.resume(2, model, opt, sched, best)
    for epoch in range(start, run.config.phase2_epochs):
        model.train()
        model.encoders.eval()
        model.policy.eval()  # frozen; L_match compares its outputs without dropout
        sums = np.zeros(3)
        batches = _shard(frame_batches(pool, run.config.batch_windows, run.rng), rank, world)
        windowed = (
            _shard(
                chunked_batches(
                    run.frames,
                    run.train_eps,
                    model.cfg.history,
                    run.config.batch_windows,
                    run.config.chunk,
                    run.rng,
                ),
                rank,
                world,
            )
            if run.config.phase2_policy_weight > 0
            else []
        )
        for step, idx in enumerate(batches):
            s_raw, e_raw, s_msk, e_msk = _paired_images(
                run.frames, idx, run.config.shift_px, run.rng
            )
            with torch.no_grad(), _autocast(run.config.bf16):
                target = tuple(t.float() for t in model.encoders(s_msk, e_msk))
            match = (
                _match_inputs(
                    model, run.frames, windowed[step % len(windowed)], run.config, run.rng
                )
                if windowed
                else None
            )
            with _autocast(run.config.bf16):
                l_causal, l_explicit, l_match = phase2(
                    s_raw, e_raw, target, run.frames.markers[torch.from_numpy(idx)], match
                )
            loss = l_causal + l_explicit + run.config.phase2_policy_weight * l_match
            if not torch.isfinite(loss):
                raise TrainingError(
                    f"phase 2 loss is {loss.item()} at epoch {epoch}: training diverged"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.causal.parameters(), 1.0)
            opt.step()
            sums += (l_causal.item(), l_explicit.item(), l_match.item())
        sched.step()
        sums = sums / max(1, len(batches))
        val = run.validation(model, model.causal, False, float(sums[0]), norm_frames)
        val_causal = (
            _mean_across_ranks(phase2_loss(losses, run.frames, val_frames, run.config.bf16))
            if len(val_frames)
            else float(sums[0] + sums[1])  # no validation episodes: the training loss
        )
        best = run.end_epoch(
            model,
            best,
            2,
            epoch,
            val,
            {"causal": sums[0], "explicit": sums[1], "match": sums[2]},
            opt,
            sched,
            val_causal=val_causal,
            select=val_causal if run.config.phase2_select == "features" else None,
            train_policy=float("nan"),
            train_explicit=_mean_across_ranks(float(sums[1])),
            train_causal=_mean_across_ranks(float(sums[0])),
            train_policy_match=_mean_across_ranks(float(sums[2])) if windowed else float("nan"),
            train_policy_first=float("nan"),
        )
    model.load_state_dict(best[1])


def _match_inputs(
    model: CivilModel,
    frames: Frames,
    batch: Batch,
    config: TrainConfig,
    rng: np.random.Generator,
) -> tuple[torch.Tensor, ...]:
    """L_match's inputs for one batch of demonstration windows: the unmasked images
    (shifted alike with the masked ones), the frozen policy's output on f_psi's features
    of the masked images, the windows and their states."""
    s_raw, e_raw, s_msk, e_msk = _paired_images(frames, batch.frames, config.shift_px, rng)
    w = torch.from_numpy(batch.windows)
    state = frames.state[torch.from_numpy(batch.frames)][w]
    with torch.no_grad(), _autocast(config.bf16):
        feats = model.encoders(s_msk, e_msk)
        want = model.policy_forward(state, *(f[w] for f in feats)).float()
    return s_raw, e_raw, want, w, state


def _schedule(
    opt: torch.optim.Optimizer, config: TrainConfig
) -> torch.optim.lr_scheduler.LRScheduler:
    if config.lr_halving_epochs:
        return torch.optim.lr_scheduler.StepLR(opt, step_size=config.lr_halving_epochs, gamma=0.5)
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda _e: 1.0)


def init_distributed() -> bool:
    """Join the process group torchrun describes in the environment, if any."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    return True
