"""The camera images a training step sees: masked (y') or not (y), randomly shifted.

Images stay uint8 (B, H, W, 3) until the encoders, which scale and resize them inside.
"""

from __future__ import annotations

import numpy as np
import torch

from civil.trainer.data import Frames


def shift_offsets(n: int, pad: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) random (dx, dy) offsets in [0, 2 pad] for ``shift``."""
    return rng.integers(0, 2 * pad + 1, size=(n, 2))


def shift(images: torch.Tensor, pad: int, offsets: np.ndarray) -> torch.Tensor:
    """Random-shift augmentation of uint8 (B, H, W, C) images: each image moved by its
    ``offsets`` row (dx, dy) minus ``pad`` px, the border pixels repeated into the gap."""
    if pad == 0:
        return images
    b, h, w, _ = images.shape
    off = torch.as_tensor(offsets, device=images.device)
    rows = (off[:, 1, None] - pad + torch.arange(h, device=images.device)).clamp(0, h - 1)
    cols = (off[:, 0, None] - pad + torch.arange(w, device=images.device)).clamp(0, w - 1)
    batch = torch.arange(b, device=images.device)[:, None, None]
    return images[batch, rows[:, :, None], cols[:, None, :]]


def masked(images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """y': pixels outside the task-relevant boxes set to zero."""
    return images * masks.unsqueeze(-1)


def frame_images(
    frames: Frames, idx: np.ndarray, use_mask: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The static and ego images of frames ``idx``, masked (y') or not (y)."""
    t = torch.from_numpy(np.asarray(idx))
    s, e = frames.static[t], frames.ego[t]
    if use_mask:
        s, e = masked(s, frames.static_mask[t]), masked(e, frames.ego_mask[t])
    return s, e


def shifted_images(
    frames: Frames,
    idx: np.ndarray,
    use_mask: bool,
    pad: int,
    offsets: tuple[np.ndarray, np.ndarray],
) -> tuple[torch.Tensor, torch.Tensor]:
    """``frame_images`` with each camera's images shifted by its (n, 2) ``offsets``."""
    s, e = frame_images(frames, idx, use_mask)
    return shift(s, pad, offsets[0]), shift(e, pad, offsets[1])
