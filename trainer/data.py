"""Training data in memory: frames, windows over them, the episode split, normalisation.

Frames of all episodes are concatenated; a window is the k+1 frame indices ending at a
step (the first frame repeats where an episode is shorter). Batches are made of chunks of
consecutive windows, so that each frame is encoded once per batch and the windows are
gathered from the encoded features.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from civil.dataset.format import Dataset, DatasetError, DatasetMeta, expected_shapes
from civil.trainer.kinematics import FrankaKinematics

MIN_STD = 1e-3


@dataclass
class Frames:
    """Every frame of a dataset, demonstrations first, then play data."""

    static: torch.Tensor  # (F, H, W, 3) uint8
    ego: torch.Tensor  # (F, h, w, 3) uint8
    static_mask: torch.Tensor  # (F, H, W) uint8
    ego_mask: torch.Tensor  # (F, h, w) uint8
    state: torch.Tensor  # (F, 8) float32
    markers: torch.Tensor  # (F, d_b) float32, NaN where not seen
    actions: torch.Tensor  # (F, 8) float32, NaN for play frames
    episodes: list[tuple[int, int]]  # (first frame, length) of each demonstration
    play: list[tuple[int, int]]  # the same for play episodes
    meta: DatasetMeta
    seen: list[bool]  # per demonstration: target region seen in training

    TENSORS = ("static", "ego", "static_mask", "ego_mask", "state", "markers", "actions")

    def to(self, device: torch.device) -> Frames:
        """The frames with every tensor on ``device`` (the whole dataset, moved once)."""
        moved = {k: getattr(self, k).to(device) for k in self.TENSORS}
        return replace(self, **moved)

    def at_sizes(self, static_hw: tuple[int, int], ego_hw: tuple[int, int]) -> Frames:
        """The frames with each camera's images and masks at the size its encoder works at,
        resized once the way the encoders resize (bilinear, ``model.preprocess``), so
        that a training step does not resize every image it shows again; an image already
        at its size is kept as it is."""
        return replace(
            self,
            static=_resized(self.static, static_hw),
            ego=_resized(self.ego, ego_hw),
            static_mask=_resized(self.static_mask[..., None], static_hw)[..., 0],
            ego_mask=_resized(self.ego_mask[..., None], ego_hw)[..., 0],
        )


RESIZE_BATCH = 256  # images resized at once (a float copy of each)


def _resized(images: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """uint8 (F, H, W, C) at (h, w): bilinear as the encoders resize, rounded back to uint8
    (a mask, 0 or 1, is 1 where more than half of it was)."""
    if tuple(images.shape[1:3]) == tuple(hw):
        return images
    out = torch.empty((images.shape[0], *hw, images.shape[-1]), dtype=torch.uint8)
    for start in range(0, images.shape[0], RESIZE_BATCH):
        x = images[start : start + RESIZE_BATCH].permute(0, 3, 1, 2).float()
        y = F.interpolate(x, size=tuple(hw), mode="bilinear", align_corners=False)
        out[start : start + RESIZE_BATCH] = (
            y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
        )
    return out


def load_frames(path: Path, demos: int = 0, play: int = -1) -> Frames:
    """Read a dataset into memory, refusing one whose shapes are not the format's.

    ``demos`` > 0 keeps the first that many demonstrations (the file must hold them), and
    ``play`` >= 0 the first that many play episodes, or all of them if the file holds fewer:
    a smaller dataset collected the same way, for learning curves.
    """
    with Dataset(path) as ds:
        shapes = expected_shapes(ds.meta)
        cols: dict[str, list[np.ndarray]] = {
            k: []
            for k in (
                "static_image",
                "ego_image",
                "static_mask",
                "ego_mask",
                "state",
                "markers",
                "actions",
            )
        }
        spans: dict[bool, list[tuple[int, int]]] = {False: [], True: []}
        seen: list[bool] = []
        n = 0
        limits = {False: demos if demos > 0 else None, True: play if play >= 0 else None}
        for is_play in (False, True):
            names = ds.names(is_play)
            limit = limits[is_play]
            if limit is not None and limit > len(names) and not is_play:
                raise DatasetError(f"{path}: holds {len(names)} demonstrations, {limit} asked for")
            for name in names[:limit]:
                g = ds.group(name, is_play)
                obs = g["obs"]
                t = int(obs["state"].shape[0])
                for key in cols:
                    if key == "actions":
                        arr = (
                            g["actions"][()]
                            if not is_play
                            else np.full((t, shapes["actions"][0]), np.nan, np.float32)
                        )
                    else:
                        arr = obs[key][()]
                    if arr.shape != (t, *shapes[key]):
                        raise DatasetError(
                            f"{path}: {name}/{key} has shape {arr.shape}, expected {(t, *shapes[key])}"
                        )
                    cols[key].append(arr)
                spans[is_play].append((n, t))
                if not is_play:
                    seen.append(bool(g.attrs.get("seen", False)))
                n += t
        if not spans[False]:
            raise DatasetError(f"{path}: holds no demonstrations")
        cat = {k: torch.from_numpy(np.concatenate(v)) for k, v in cols.items()}
        return Frames(
            static=cat["static_image"],
            ego=cat["ego_image"],
            static_mask=cat["static_mask"],
            ego_mask=cat["ego_mask"],
            state=cat["state"].float(),
            markers=cat["markers"].float(),
            actions=cat["actions"].float(),
            episodes=spans[False],
            play=spans[True],
            meta=ds.meta,
            seen=seen,
        )


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Demonstration indices for training and validation: whole episodes, never windows."""
    order = np.random.default_rng(seed).permutation(n).tolist()
    n_val = round(val_fraction * n)
    if val_fraction > 0 and n >= 2:
        n_val = max(1, n_val)
    n_val = min(n_val, n - 1)
    return sorted(order[n_val:]), sorted(order[:n_val])


@dataclass(frozen=True)
class Normalisation:
    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    marker_mean: np.ndarray
    marker_std: np.ndarray
    grasp_mean: np.ndarray  # of the grasp point from the joint positions (forward kinematics)
    grasp_std: np.ndarray
    twist_mean: np.ndarray  # of the grasp point's twist, J(q) dq, under the actions
    twist_std: np.ndarray
    base_from_static: np.ndarray  # 4x4, the static camera's pose in the robot's frame

    @classmethod
    def fit(cls, frames: Frames, episodes: list[int]) -> Normalisation:
        """Statistics over the training demonstrations only; markers ignore NaN."""
        idx = np.concatenate(
            [np.arange(s, s + t) for s, t in (frames.episodes[i] for i in episodes)]
        )
        state = frames.state[idx].numpy()
        actions = frames.actions[idx].numpy()
        markers = frames.markers[idx].numpy()
        kin = FrankaKinematics()
        with torch.no_grad():
            grasp = kin(frames.state[idx, :7]).numpy()
            twist = kin.twist(frames.state[idx, :7], frames.actions[idx, :7]).numpy()
        pose = frames.meta.cameras["static"].world_from_camera
        # The simulator's world frame is the robot's base frame; a real robot's static
        # camera is calibrated in the robot's frame.
        base_from_static = np.asarray(pose if pose is not None else np.eye(4), np.float32)
        seen = ~np.isnan(markers).any(axis=1)
        m = markers[seen] if seen.any() else np.zeros((1, markers.shape[1]), np.float32)
        return cls(
            state_mean=state.mean(0),
            state_std=np.maximum(state.std(0), MIN_STD),
            action_mean=actions.mean(0),
            action_std=np.maximum(actions.std(0), MIN_STD),
            marker_mean=m.mean(0),
            marker_std=np.maximum(m.std(0), MIN_STD),
            grasp_mean=grasp.mean(0),
            grasp_std=np.maximum(grasp.std(0), MIN_STD),
            twist_mean=twist.mean(0),
            twist_std=np.maximum(twist.std(0), MIN_STD),
            base_from_static=base_from_static,
        )

    NAMES = ("state", "action", "marker", "grasp", "twist")

    def load_into(self, model: torch.nn.Module) -> None:
        """Copy the statistics into a model's ``<name>_mean`` / ``<name>_std`` buffers."""
        for name in self.NAMES:
            getattr(model, f"{name}_mean").copy_(torch.from_numpy(getattr(self, f"{name}_mean")))
            getattr(model, f"{name}_std").copy_(torch.from_numpy(getattr(self, f"{name}_std")))
        model.base_from_static.copy_(torch.from_numpy(self.base_from_static))


def windows(frames: Frames, episodes: list[int], history: int) -> np.ndarray:
    """(W, k+1) frame indices of every window ending in the given demonstrations."""
    out = []
    for i in episodes:
        start, length = frames.episodes[i]
        steps = np.arange(length)
        rel = np.maximum(steps[:, None] + np.arange(-history, 1)[None, :], 0)
        out.append(start + rel)
    return np.concatenate(out) if out else np.zeros((0, history + 1), dtype=np.int64)


def first_frames(frames: Frames) -> np.ndarray:
    """(F,) bool: whether each frame is the first of a demonstration."""
    out = np.zeros(len(frames.state), dtype=bool)
    out[[start for start, _ in frames.episodes]] = True
    return out


@dataclass(frozen=True)
class Batch:
    frames: np.ndarray  # (F_b,) global frame indices to encode, each once
    windows: np.ndarray  # (B, k+1) positions into ``frames``
    targets: np.ndarray  # (B,) global index of each window's last frame


def make_batch(window_rows: np.ndarray) -> Batch:
    unique, inverse = np.unique(window_rows, return_inverse=True)
    return Batch(
        frames=unique, windows=inverse.reshape(window_rows.shape), targets=window_rows[:, -1]
    )


def chunked_batches(
    frames: Frames,
    episodes: list[int],
    history: int,
    batch_windows: int,
    chunk: int,
    rng: np.random.Generator,
) -> list[Batch]:
    """One epoch: every window once, grouped into chunks of consecutive steps, chunks
    shuffled and packed into batches of about ``batch_windows`` windows."""
    chunks = []
    for i in episodes:
        rows = windows(frames, [i], history)
        offset = int(rng.integers(chunk))
        cuts = list(range(offset, len(rows), chunk))
        pieces = np.split(rows, cuts) if cuts else [rows]
        chunks.extend(p for p in pieces if len(p))
    order = rng.permutation(len(chunks))
    per = max(1, batch_windows // chunk)
    # A batch of one frame (a demonstration's first window alone, whose history repeats
    # the first frame) cannot train a BatchNorm: it joins its neighbour.
    packed: list[np.ndarray] = []  # the windows of each batch
    for b in range(0, len(order), per):
        these = np.concatenate([chunks[j] for j in order[b : b + per]])
        if packed and np.unique(packed[-1]).size < 2:
            packed[-1] = np.concatenate([packed[-1], these])
        else:
            packed.append(these)
    if len(packed) > 1 and np.unique(packed[-1]).size < 2:
        packed[-2:] = [np.concatenate(packed[-2:])]
    return [make_batch(r) for r in packed]


def frame_batches(indices: np.ndarray, batch: int, rng: np.random.Generator) -> list[np.ndarray]:
    """One epoch of shuffled frames in batches of ``batch`` (at least 2: a batch of one
    frame cannot train a BatchNorm); a last batch of one frame joins the batch before."""
    order = rng.permutation(indices)
    size = max(2, batch)
    out = [order[i : i + size] for i in range(0, len(order), size)]
    if len(out) > 1 and len(out[-1]) < 2:
        out[-2:] = [np.concatenate(out[-2:])]
    return out


def episode_frames(spans: list[tuple[int, int]], which: list[int] | None = None) -> np.ndarray:
    chosen = spans if which is None else [spans[i] for i in which]
    if not chosen:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([np.arange(s, s + t) for s, t in chosen])
