"""Can the phase-1 encoder learn the marker readings alone, and how do batches made of few
scenes slow it?

    python bench/explicit_probe.py DATA.hdf5 [--steps 800] [--batch random|chunked]
        [--frames 64] [--json]

Trains a fresh phase-1 encoder (the fast preset's) with L_explicit only, on masked images
of the training demonstrations, and prints the loss every 200 steps and the R^2 of the
explicit features against the marker readings per dimension, on training and validation
frames. ``--batch random``: ``--frames`` frames (64) drawn from all training episodes.
``--batch chunked``: like the trainer's batches at the fast preset (32 windows in chunks
of 16), 19 consecutive frames from each of 2 episodes: a batch shows only 2 scenes, and
within an episode the marked objects (and so the targets) hardly change.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from civil.trainer.config import preset
from civil.trainer.data import Normalisation, episode_frames, load_frames, split_episodes
from civil.trainer.model import CivilModel
from civil.trainer.train import _images, explicit_loss

CHUNK_FRAMES = 19  # 16 windows of history 4
CHUNKS = 2


def r2(model: CivilModel, frames, idx: np.ndarray) -> list[float]:
    with torch.no_grad():
        explicit = model.encoders(*_images(frames, idx, use_mask=True))[0]
    pred = (explicit * model.marker_std + model.marker_mean).numpy()
    b = frames.markers[torch.from_numpy(idx)].numpy()
    out = []
    for d in range(b.shape[1]):
        ok = ~np.isnan(b[:, d])
        var = b[ok, d].var()
        out.append(float(1 - ((pred[ok, d] - b[ok, d]) ** 2).mean() / var) if var > 1e-8 else None)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path)
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--batch", choices=("random", "chunked"), default="random")
    p.add_argument("--frames", type=int, default=64, help="frames per random batch")
    p.add_argument("--demos", type=int, default=40)
    p.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1; 0: torch's choice)"
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.frames < 1:
        p.error(f"--frames must be at least 1, got {args.frames}")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    frames = load_frames(args.data, args.demos, 0)
    cfg = replace(preset("fast", "civil").model, marker_dim=frames.meta.marker_dim)
    model = CivilModel(cfg, with_causal=False)
    train_eps, val_eps = split_episodes(len(frames.episodes), 0.1, 0)
    Normalisation.fit(frames, train_eps).load_into(model)
    idx = episode_frames(frames.episodes, train_eps)
    opt = torch.optim.AdamW(model.encoders.parameters(), lr=3e-4)
    losses, t0 = [], time.perf_counter()
    for step in range(args.steps):
        if args.batch == "random":
            pick = rng.choice(idx, args.frames)
        else:
            parts = []
            for ep in rng.choice(train_eps, CHUNKS, replace=False):
                start, length = frames.episodes[ep]
                a = int(rng.integers(0, max(1, length - CHUNK_FRAMES)))
                parts.append(np.arange(start + a, start + min(length, a + CHUNK_FRAMES)))
            pick = np.concatenate(parts)
        explicit = model.encoders(*_images(frames, pick, use_mask=True))[0]
        loss = explicit_loss(model, explicit, frames.markers[torch.from_numpy(pick)])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if not args.json and step % 200 == 199:
            window = np.mean(losses[-50:])
            print(f"step {step + 1}: L_explicit {window:.3f} ({time.perf_counter() - t0:.0f} s)")
    result = {
        "data": str(args.data),
        "batch": args.batch,
        "steps": args.steps,
        "final_l_explicit": float(np.mean(losses[-50:])),
        "train_r2": r2(model, frames, idx[::3]),
        "val_r2": r2(model, frames, episode_frames(frames.episodes, val_eps)),
    }
    if args.json:
        print(json.dumps(result))
        return 0
    for key in ("train_r2", "val_r2"):
        print(key, " ".join("-" if v is None else f"{v:.2f}" for v in result[key]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
