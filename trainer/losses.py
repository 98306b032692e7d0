"""The CIVIL losses, as modules so that DistributedDataParallel can wrap them.

Phase 1: L = L_policy + L_explicit, where L_explicit is the MSE between phi_explicit and
the normalised marker readings on frames where the marker was seen, and L_policy weighs
each demonstration's first window by ``first_window_weight``. With marker_select's gate,
L_policy also has the gate's cross-entropy against the marker each demonstration reached.

Phase 2: f_psi frozen; the causal encoders c_lambda learn from unmasked images to give the
features f_psi gives on masked ones: L_causal = ||f_psi(y') - c_lambda(y)||^2, plus
L_explicit on their explicit part, as in the paper.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from civil.trainer.data import Batch, Frames, episode_frames, first_frames
from civil.trainer.model import CivilModel, Encoders

Features = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # explicit, implicit, ego


def first_weighted(per_window: torch.Tensor, is_first: torch.Tensor, weight: float) -> torch.Tensor:
    """The mean of per-window errors with each demonstration's first window weighed
    ``weight`` and the others 1: how L_policy, and the validation objective, weigh them."""
    w = torch.where(is_first, weight, 1.0).to(per_window.dtype)
    return (per_window * w).sum() / w.sum()


def explicit_loss(m: CivilModel, explicit: torch.Tensor, markers: torch.Tensor) -> torch.Tensor:
    """MSE of phi_explicit against normalised markers, over frames where they were seen."""
    seen = ~torch.isnan(markers).any(dim=1)
    if not seen.any():
        return explicit.sum() * 0.0
    target = (markers[seen] - m.marker_mean) / m.marker_std
    return F.mse_loss(explicit[seen].float(), target)


def gate_loss(gate: torch.Tensor, reached: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the gate's weights (B, m) against the reached slots (B,), over the
    windows that have one."""
    known = reached >= 0
    if not known.any():
        return gate.sum() * 0.0
    return F.nll_loss(gate[known].float().clamp_min(1e-8).log(), reached[known])


def causal_loss(got: Features, target: Features) -> torch.Tensor:
    """L_causal: the mean over the feature groups of each group's mean squared error."""
    errors = [F.mse_loss(g.float(), t.float()) for g, t in zip(got, target, strict=True)]
    return sum(errors) / len(errors)


@torch.no_grad()
def reached_markers(model: CivilModel, frames: Frames) -> torch.Tensor:
    """(F,) per frame of each demonstration: the marker slot of the marked object that
    the grasp point came closest to over the demonstration (-1 on play frames and where no
    marker was ever seen): what select_target_weight teaches the gate."""
    out = torch.full((len(frames.state),), -1, dtype=torch.long, device=frames.state.device)
    for start, length in frames.episodes:
        rows = slice(start, start + length)
        at = model.marker_positions(frames.markers[rows].float())  # (L, m, 3), NaN unseen
        grasp = model.kinematics(frames.state[rows, :7].float())  # (L, 3)
        closest = torch.nan_to_num((at - grasp[:, None]).norm(dim=-1), nan=float("inf"))
        closest = closest.amin(dim=0)
        if torch.isfinite(closest).any():
            out[rows] = int(closest.argmin())
    return out


def marked_play_frames(frames: Frames) -> np.ndarray:
    """The play frames on which every marker was seen: where L_explicit has a target."""
    idx = episode_frames(frames.play)
    seen = ~torch.isnan(frames.markers[torch.from_numpy(idx)]).any(dim=1)
    return idx[seen.cpu().numpy()]


class Phase1(nn.Module):
    """Encoders + policy; ``forward`` returns (L_policy, L_explicit, first-window MSE).

    The features are the encoders' on ``static`` and ``ego`` (the images of
    ``batch.frames``, then those of ``extra``: frames for L_explicit alone, play, which
    has no actions), or ``cached`` ones of ``batch.frames`` (the policy's epochs on frozen
    encoders: no L_explicit, which has nothing left to train then).

    L_policy weighs each window's squared error by ``first_weight`` where the window is a
    demonstration's first (``is_first``, per frame of the dataset) and by 1 elsewhere, over
    the sum of the weights. The third output is the unweighted MSE of the batch's first
    windows (NaN without one), detached, for the history.
    """

    def __init__(
        self,
        model: CivilModel,
        frames: Frames,
        marker_loss: bool,
        detach_explicit: bool,
        first_weight: float,
        reached: torch.Tensor | None,
        gate_weight: float,
    ) -> None:
        super().__init__()
        self.model = model
        self.frames = frames
        self.marker_loss = marker_loss
        self.detach_explicit = detach_explicit
        self.first_weight = first_weight
        self.is_first = torch.from_numpy(first_frames(frames)).to(frames.state.device)
        self.reached = reached
        self.gate_weight = gate_weight if reached is not None else 0.0  # no gate, no label
        with torch.no_grad():  # per frame: the grasp point, and the target of its window
            self.grasp = model.kinematics(frames.state[:, :7])
            self.target = model.policy_target(frames.state, frames.actions)

    def forward(
        self,
        batch: Batch,
        static: torch.Tensor | None = None,
        ego: torch.Tensor | None = None,
        extra: np.ndarray | None = None,
        cached: Features | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m, frames = self.model, self.frames
        n = len(batch.frames)
        if cached is None:
            assert static is not None and ego is not None
            explicit_all, implicit, ego_f = m.encoders(static, ego)  # (F_b + extra, *)
        else:
            explicit_all, implicit, ego_f = cached
        explicit = explicit_all[:n]
        w = torch.from_numpy(batch.windows).to(explicit.device)
        at = torch.from_numpy(batch.frames).to(explicit.device)[w]  # (B, T) frame indices
        last = torch.from_numpy(batch.targets).to(explicit.device)
        to_policy = explicit.detach() if self.detach_explicit else explicit
        per_window = m.policy_error(
            frames.state[at],
            to_policy[w],
            implicit[w],
            ego_f[w],
            self.target[last],
            self.grasp[at],
        )
        first = self.is_first[last]
        l_policy = first_weighted(per_window, first, self.first_weight)
        if self.gate_weight:  # the gate, taught the marker each demonstration reached
            end = w[:, -1]
            gate = m.policy.selection(implicit[end], ego_f[end])
            assert self.reached is not None
            l_policy = l_policy + self.gate_weight * gate_loss(gate, self.reached[last])
        l_first = (
            per_window[first].mean().detach()
            if first.any()
            else per_window.new_tensor(float("nan"))
        )
        if cached is not None:
            return l_policy, l_policy.new_tensor(float("nan")), l_first
        seen = batch.frames if extra is None else np.concatenate([batch.frames, extra])
        markers = frames.markers[torch.from_numpy(seen).to(explicit.device)]
        l_explicit = explicit_loss(m, explicit_all, markers)
        return l_policy, l_explicit if self.marker_loss else l_explicit.detach() * 0, l_first


class Phase2(nn.Module):
    """Causal encoders; ``forward`` returns (L_causal, L_explicit)."""

    def __init__(self, model: CivilModel, marker_loss: bool) -> None:
        super().__init__()
        assert model.causal is not None
        self.causal: Encoders = model.causal
        self.model = model
        self.marker_loss = marker_loss

    def forward(
        self, static: torch.Tensor, ego: torch.Tensor, target: Features, markers: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.losses(self.causal(static, ego), target, markers)

    def losses(
        self, got: Features, target: Features, markers: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """L_causal and L_explicit of the causal encoders' features ``got``."""
        l_causal = causal_loss(got, target)
        l_explicit = explicit_loss(self.model, got[0], markers)
        if not self.marker_loss:
            l_explicit = l_explicit.detach() * 0
        return l_causal, l_explicit
