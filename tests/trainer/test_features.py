"""The random-shift augmentation, and the features of frozen encoders cached per frame and
shift: what the policy's epochs and phase 2 read instead of images."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from civil.trainer.config import ModelConfig
from civil.trainer.device import Device
from civil.trainer.features import encode
from civil.trainer.images import masked, shift, shift_offsets
from civil.trainer.model import CivilModel

CPU = Device.resolve("cpu", bf16=False)


def _reference_shift(images: torch.Tensor, pad: int, offsets: np.ndarray) -> torch.Tensor:
    """The augmentation as it was first written, one image at a time: pad each side by
    ``pad`` px repeating the border, then crop the image's size at (dy, dx)."""
    _, h, w, _ = images.shape
    x = F.pad(images.permute(0, 3, 1, 2).float(), (pad, pad, pad, pad), mode="replicate")
    out = torch.stack([x[i, :, dy : dy + h, dx : dx + w] for i, (dx, dy) in enumerate(offsets)])
    return out.permute(0, 2, 3, 1).to(torch.uint8)


def test_shift_is_the_padded_crop_of_each_image() -> None:
    rng = np.random.default_rng(0)
    for _ in range(30):
        b, h, w = rng.integers(1, 6), rng.integers(4, 40), rng.integers(4, 40)
        pad = int(rng.integers(1, 6))
        images = torch.from_numpy(rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8))
        offsets = shift_offsets(b, pad, rng)
        assert offsets.shape == (b, 2) and offsets.min() >= 0 and offsets.max() <= 2 * pad
        got = shift(images, pad, offsets)
        assert got.dtype == torch.uint8 and got.shape == images.shape
        assert torch.equal(got, _reference_shift(images, pad, offsets)), (b, h, w, pad, offsets)
    images = torch.from_numpy(rng.integers(0, 256, (3, 9, 7, 3), dtype=np.uint8))
    assert torch.equal(shift(images, 2, np.full((3, 2), 2)), images)  # (pad, pad): unmoved
    assert shift(images, 0, np.zeros((3, 2), np.int64)) is images
    moved = shift(images, 2, np.array([[4, 2]] * 3))  # 2 px to the left
    assert torch.equal(moved[:, :, :5], images[:, :, 2:])


def _frames(n: int, seed: int = 0) -> SimpleNamespace:
    """Random camera images and masks of ``n`` frames, the fields ``encode`` reads."""
    g = torch.Generator().manual_seed(seed)

    def images(h: int, w: int) -> torch.Tensor:
        return torch.randint(0, 256, (n, h, w, 3), generator=g, dtype=torch.uint8)

    def masks(h: int, w: int) -> torch.Tensor:
        return (torch.rand(n, h, w, generator=g) < 0.7).to(torch.uint8)

    return SimpleNamespace(
        static=images(52, 56), ego=images(36, 34), static_mask=masks(52, 56), ego_mask=masks(36, 34)
    )


def _encoders():
    torch.manual_seed(0)
    model = CivilModel(ModelConfig(static_size=(48, 48), ego_size=(32, 32)), with_causal=False)
    encoders = model.encoders.train()
    for m in encoders.modules():  # BatchNorm statistics other than the initial ones
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    return encoders


@pytest.mark.parametrize("use_mask", [True, False])
def test_cached_features_are_the_encoders_on_the_shifted_images(use_mask: bool) -> None:
    frames = _frames(14)
    encoders = _encoders()
    idx = np.array([9, 2, 11, 5, 2, 0])  # unsorted, one twice
    cache = encode(encoders, frames, idx, use_mask, CPU, shifts=3, pad=2, seed=5)
    assert encoders.training  # left as it was found
    assert cache.idx.tolist() == [0, 2, 5, 9, 11] and cache.shifts == 3
    n = len(cache.idx)
    assert cache.explicit.shape == (3, n, 6) and cache.implicit.shape == (3, n, 32)
    assert cache.ego.shape == (3, n, 32)
    for offsets in (cache.static_offsets, cache.ego_offsets):
        assert offsets.shape == (3, n, 2) and offsets.min() >= 0 and offsets.max() <= 4
    assert not np.array_equal(cache.static_offsets, cache.ego_offsets)  # drawn per camera
    t = torch.from_numpy(cache.idx)
    s, e = frames.static[t], frames.ego[t]
    if use_mask:
        s, e = masked(s, frames.static_mask[t]), masked(e, frames.ego_mask[t])
    encoders.eval()
    for k in range(3):
        with torch.no_grad():
            want = encoders(shift(s, 2, cache.static_offsets[k]), shift(e, 2, cache.ego_offsets[k]))
        for got, w in zip((cache.explicit[k], cache.implicit[k], cache.ego[k]), want, strict=True):
            torch.testing.assert_close(got, w, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(cache.implicit[0], cache.implicit[1])  # the shifts show
    again = encode(encoders, frames, idx, use_mask, CPU, shifts=3, pad=2, seed=5)
    assert np.array_equal(again.static_offsets, cache.static_offsets)
    assert torch.equal(again.implicit, cache.implicit)
    other = encode(encoders, frames, idx, use_mask, CPU, shifts=3, pad=2, seed=6)
    assert not np.array_equal(other.static_offsets, cache.static_offsets)


def test_without_a_shift_the_cache_holds_the_images_as_they_are() -> None:
    frames = _frames(6, seed=1)
    encoders = _encoders()
    cache = encode(encoders, frames, np.arange(6), False, CPU, shifts=4, pad=0)
    assert cache.shifts == 1  # nothing to draw: one pass
    with torch.no_grad():
        want = encoders.eval()(frames.static, frames.ego)
    for got, w in zip(cache.take(np.arange(6)), want, strict=True):
        torch.testing.assert_close(got, w, rtol=1e-4, atol=1e-5)


def test_take_returns_each_frames_row_under_its_shift() -> None:
    frames = _frames(12, seed=2)
    cache = encode(_encoders(), frames, np.array([10, 3, 7, 1]), True, CPU, 3, 2, seed=0)
    assert cache.idx.tolist() == [1, 3, 7, 10]
    asked = np.array([10, 1, 10, 7, 3])  # unsorted, one twice
    which = np.array([2, 0, 1, 1, 2])
    explicit, implicit, ego = cache.take(asked, which)
    for i, (frame, k) in enumerate(zip(asked, which, strict=True)):
        row = cache.idx.tolist().index(frame)
        assert torch.equal(explicit[i], cache.explicit[k, row])
        assert torch.equal(implicit[i], cache.implicit[k, row])
        assert torch.equal(ego[i], cache.ego[k, row])
    first = cache.take(asked)  # without shifts: the first
    rows = [cache.idx.tolist().index(f) for f in asked]
    assert torch.equal(first[1], cache.implicit[0, rows])
    s_off, e_off = cache.offsets(asked, which)
    assert np.array_equal(s_off, cache.static_offsets[which, rows])
    assert np.array_equal(e_off, cache.ego_offsets[which, rows])
    with pytest.raises(AssertionError, match="not cached"):
        cache.take(np.array([5]))
    with pytest.raises(AssertionError, match="not cached"):
        cache.take(np.array([11]))
