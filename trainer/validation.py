"""Validation: the policy's error on whole validation episodes, and precise BatchNorm.

The epoch a phase keeps is the one with the lowest validation objective: the action MSE on
the validation episodes weighted as L_policy weighs it (a demonstration's first window by
``first_window_weight``), in phase 2 measured through the causal encoders, what the robot
will run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from civil.trainer.data import Frames, first_frames, make_batch, windows
from civil.trainer.device import Device
from civil.trainer.features import ENCODE_BATCH, FeatureCache
from civil.trainer.images import frame_images
from civil.trainer.losses import first_weighted
from civil.trainer.model import CivilModel, Encoders

NORM_FRAMES = 1024  # frames a precise-BatchNorm pass reads (a fixed sample of the pool)


@dataclass(frozen=True)
class Validation:
    """The policy's error on whole validation episodes (normalised units of its output)."""

    action_mse: float  # every window alike
    first_mse: float  # the demonstrations' first windows alone
    objective: float  # weighted as L_policy (first windows by first_weight): chooses the epoch
    gate_accuracy: float = float("nan")  # the gate's argmax on the reached marker


@torch.no_grad()
def validate(
    model: CivilModel,
    frames: Frames,
    episodes: list[int],
    features: FeatureCache,
    first_weight: float = 1.0,
    reached: torch.Tensor | None = None,
) -> Validation:
    """The action MSE on ``episodes`` from their frames' ``features`` (unshifted), all
    windows and first windows, and the objective L_policy trains. With ``reached`` (see
    ``losses.reached_markers``) and the gate, also the share of the windows with a reached
    marker whose gate, at the window's last step, puts its largest weight on that marker."""
    nan = float("nan")
    if not episodes:
        return Validation(nan, nan, nan)
    model.eval()
    rows = windows(frames, episodes, model.cfg.history)
    is_first_frame = torch.from_numpy(first_frames(frames))
    per_window, first = [], []
    hits, labelled = 0, 0
    gated = reached is not None and model.policy.select is not None
    device = features.explicit.device
    for i in range(0, len(rows), ENCODE_BATCH):
        batch = make_batch(rows[i : i + ENCODE_BATCH])
        ex, im, eg = features.take(batch.frames)
        w = torch.from_numpy(batch.windows).to(device)
        state = frames.state[torch.from_numpy(batch.frames).to(device)][w]
        last = torch.from_numpy(batch.targets).to(device)
        target = model.policy_target(frames.state[last], frames.actions[last])
        per_window.append(model.policy_error(state, ex[w], im[w], eg[w], target))
        first.append(is_first_frame[torch.from_numpy(batch.targets)].to(device))
        if gated:
            assert reached is not None
            end, label = w[:, -1], reached[last]
            choice = model.policy.selection(im[end], eg[end]).argmax(dim=-1)
            known = label >= 0
            hits += int((choice[known] == label[known]).sum())
            labelled += int(known.sum())
    err, is_first = torch.cat(per_window).double(), torch.cat(first)
    return Validation(
        action_mse=float(err.mean()),
        first_mse=float(err[is_first].mean()) if is_first.any() else nan,
        objective=float(first_weighted(err, is_first, first_weight)),
        gate_accuracy=hits / labelled if labelled else nan,
    )


@torch.no_grad()
def recalibrate_norms(
    encoders: Encoders, frames: Frames, idx: np.ndarray, use_mask: bool, device: Device
) -> None:
    """Precise BatchNorm: every BatchNorm of ``encoders`` gets as running statistics the
    plain average of its batch statistics over the frames ``idx`` (batches of up to 256,
    in train mode), instead of the exponential average of the last training steps."""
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
    for part in np.array_split(idx, -(-len(idx) // ENCODE_BATCH)):
        with device.autocast():  # the statistics only; no graph to keep
            encoders(*frame_images(frames, part, use_mask))
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    encoders.train(was_training)
