"""Can the static encoder tell whether the light is on? The decision light and stack turn on.

    python bench/light_probe.py DATA.hdf5 [--steps 400] [--masked] [--json]

Trains a fresh static encoder of the fast preset to classify single static frames of the
training demonstrations as light on or off (binary cross-entropy on one output), then
reports the accuracy on held-out frames: the validation demonstrations (the train
distribution, where the toy block's colour also tells) and the play episodes (random
scenes, where only the bulb tells). ``--masked`` trains on the
masked images y' that CIVIL's phase-1 encoder sees (the bulb is named in the prompts, so
it stays in them); by default the unmasked images BC sees.

Single frames, no policy: it separates "the encoder cannot see the light" from "the
policy does not use it".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from civil.dataset.format import Dataset
from civil.trainer.config import preset
from civil.trainer.data import episode_frames, load_frames, split_episodes
from civil.trainer.model import ImageEncoder
from civil.trainer.train import _images


def light_labels(path: Path, frames) -> np.ndarray:
    """Per frame, 1 where its episode's light is on (demonstrations first, then play)."""
    out = np.zeros(len(frames.state), np.float32)
    with Dataset(path) as ds:
        for is_play, spans in ((False, frames.episodes), (True, frames.play)):
            for name, (start, length) in zip(ds.names(is_play), spans, strict=False):
                on = json.loads(ds.group(name, is_play).attrs["scenario"])["light_on"]
                out[start : start + length] = float(on)
    return out


def accuracy(net: ImageEncoder, frames, idx: np.ndarray, labels: np.ndarray, masked: bool) -> float:
    hits = []
    with torch.no_grad():
        for part in np.array_split(idx, max(1, len(idx) // 128)):
            logit = net(_images(frames, part, use_mask=masked)[0])[:, 0]
            hits.append((logit > 0).numpy() == labels[part].astype(bool))
    return float(np.concatenate(hits).mean())


def probe(frames, labels, train_idx, held_out, args) -> dict:
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = preset("fast", "bc").model
    net = ImageEncoder(cfg, cfg.static_size, 1)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    target = torch.from_numpy(labels)
    losses, t0 = [], time.perf_counter()
    for _ in range(args.steps):
        pick = rng.choice(train_idx, 64)
        logit = net(_images(frames, pick, use_mask=args.masked)[0])[:, 0]
        loss = F.binary_cross_entropy_with_logits(logit, target[torch.from_numpy(pick)])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    net.eval()
    out = {"final_loss": float(np.mean(losses[-50:]))}
    out["train_accuracy"] = accuracy(net, frames, train_idx[::3], labels, args.masked)
    for name, idx in held_out.items():
        out[f"{name}_accuracy"] = accuracy(net, frames, idx, labels, args.masked)
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=Path)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--demos", type=int, default=40)
    p.add_argument("--masked", action="store_true", help="train on the masked images y'")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    frames = load_frames(args.data, args.demos)
    if frames.meta.task not in ("light", "stack"):
        p.error(f"{args.data}: a {frames.meta.task} dataset; the light decides light and stack")
    labels = light_labels(args.data, frames)
    train_eps, val_eps = split_episodes(len(frames.episodes), 0.1, 0)
    train_idx = episode_frames(frames.episodes, train_eps)
    held_out = {"val": episode_frames(frames.episodes, val_eps)}
    if frames.play:
        held_out["play"] = episode_frames(frames.play, range(len(frames.play)))
    row = probe(frames, labels, train_idx, held_out, args)
    if args.json:
        print(json.dumps({"data": str(args.data), "masked": args.masked, **row}))
        return 0
    print("| images | " + " | ".join(row) + " |")
    print("|---|" + "---:|" * len(row))
    values = " | ".join(f"{v:.3f}" for v in row.values())
    print(f"| {'masked' if args.masked else 'unmasked'} | {values} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
