"""Features of frozen encoders, computed once per frame and shift and looked up after.

Once the encoders stop training, a step needs their features, not their pixels: the
policy's epochs of phase 1 read f_psi's features of the demonstration frames, phase 2
regresses f_psi's features of the masked images, and a validation reads the features of
the validation frames. Each is a forward pass per frame and shift, once, instead of once
per step; a step then costs the policy (or the causal encoders) alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from civil.trainer.data import Frames
from civil.trainer.device import Device
from civil.trainer.images import shift_offsets, shifted_images
from civil.trainer.losses import Features
from civil.trainer.model import Encoders

ENCODE_BATCH = 256  # frames a forward pass encodes at once


@dataclass(frozen=True)
class FeatureCache:
    """Features of the frames ``idx`` under ``shifts`` shifts each: (K, n, *) per group,
    with the (K, n, 2) offsets of each camera's shift (``images.shift``)."""

    idx: np.ndarray  # (n,) frame indices, sorted
    explicit: torch.Tensor  # (K, n, d_b)
    implicit: torch.Tensor  # (K, n, ds)
    ego: torch.Tensor  # (K, n, de)
    static_offsets: np.ndarray  # (K, n, 2)
    ego_offsets: np.ndarray  # (K, n, 2)

    @property
    def shifts(self) -> int:
        return self.explicit.shape[0]

    def rows(self, frames: np.ndarray) -> np.ndarray:
        """Positions in the cache of the frame indices ``frames`` (all must be cached)."""
        pos = np.searchsorted(self.idx, frames)
        assert np.all(self.idx[np.minimum(pos, len(self.idx) - 1)] == frames), "frame not cached"
        return pos

    def take(self, frames: np.ndarray, which: np.ndarray | None = None) -> Features:
        """The features of ``frames`` (n,), each under its shift ``which`` (n,) (0: all)."""
        rows = torch.from_numpy(self.rows(frames)).to(self.explicit.device)
        k = (
            torch.zeros_like(rows)
            if which is None
            else torch.from_numpy(np.asarray(which)).to(rows.device)
        )
        return self.explicit[k, rows], self.implicit[k, rows], self.ego[k, rows]

    def offsets(self, frames: np.ndarray, which: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each camera's shift offsets (n, 2) of ``frames`` under their shifts ``which``."""
        rows = self.rows(frames)
        return self.static_offsets[which, rows], self.ego_offsets[which, rows]


@torch.no_grad()
def encode(
    encoders: Encoders,
    frames: Frames,
    idx: np.ndarray,
    use_mask: bool,
    device: Device,
    shifts: int = 1,
    pad: int = 0,
    seed: int = 0,
) -> FeatureCache:
    """``encoders``' features (in eval mode) of frames ``idx``, masked or not, under
    ``shifts`` random shifts of up to ``pad`` px each, drawn from ``seed`` (with ``pad``
    0: the images as they are, once)."""
    idx = np.unique(np.asarray(idx))
    shifts = shifts if pad else 1
    rng = np.random.default_rng([seed, 0x5EED])
    offsets = [
        np.stack([shift_offsets(len(idx), pad, rng) for _ in range(shifts)]) for _cam in range(2)
    ]
    was_training = encoders.training
    encoders.eval()
    groups: list[list[torch.Tensor]] = [[], [], []]
    for k in range(shifts):
        parts: list[list[torch.Tensor]] = [[], [], []]
        for start in range(0, len(idx), ENCODE_BATCH):
            span = slice(start, start + ENCODE_BATCH)
            s, e = shifted_images(
                frames, idx[span], use_mask, pad, (offsets[0][k, span], offsets[1][k, span])
            )
            with device.autocast():
                for part, f in zip(parts, encoders(s, e), strict=True):
                    part.append(f.float())
        for group, part in zip(groups, parts, strict=True):
            group.append(torch.cat(part))
    encoders.train(was_training)
    explicit, implicit, ego = (torch.stack(g) for g in groups)
    return FeatureCache(idx, explicit, implicit, ego, offsets[0], offsets[1])
