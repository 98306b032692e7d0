"""Can an encoder learn light's state from the first step alone, the way the policy must?

    python bench/gate_probe.py TRAIN.hdf5 TEST.hdf5 [--epochs 30] [--seed 0]
                               [--features pooled keypoints bit none] [--json]

Light's first step is a gate: toward the green button if the light is on, the blue one if
it is off, and the buttons' sides are drawn per scenario, so nothing but the bulb says
which (docs/RESULTS.md, tenth round). From the second step on the hand's own motion says
it. This probe trains the policy transformer on the demonstrations of TRAIN with the
ground-truth marker positions as its explicit features (carried forward where a button
is out of view) and, as its implicit features, one of:

- ``pooled``: the preset's static encoder (small CNN with pooled features) on the masked
  images y' that CIVIL's phase 1 sees;
- ``keypoints``: the same encoder without the pooled features (the small CNN before them);
- ``bit``: the true light, +1 or -1, as one feature (the ceiling);
- ``none``: nothing (the floor: the policy guesses the first step).

History 0, no ego camera, L_policy with each demonstration's first window weighed 10 (as
``civil-train --first-window-weight 10``), the preset's optimiser, 2 px shifts. Every five
epochs it reports the first windows' MSE on TRAIN's demonstrations and on TEST's (other
scenarios of the same distribution; normalised units, where predicting the mean first
step scores the variance of the first steps, about 0.5). An encoder that learns the light
from this signal brings TEST's close to ``bit``'s; one that cannot stays at ``none``'s.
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
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the other bench scripts

from light_probe import light_labels
from policy_ceiling import carried_forward

from civil.trainer.config import preset
from civil.trainer.data import Frames, Normalisation, first_frames, load_frames, make_batch, windows
from civil.trainer.model import CivilModel, ImageEncoder
from civil.trainer.train import _images, first_weighted, shift

FEATURES = ("pooled", "keypoints", "bit", "none")
FIRST_WEIGHT = 10.0


class _Side:
    """One dataset as the probe reads it: frames, the light, the windows (history 0)."""

    def __init__(self, path: Path) -> None:
        self.frames: Frames = load_frames(path, 0, 0)
        f = self.frames
        if f.meta.task != "light":
            raise SystemExit(f"gate_probe: {path} is a {f.meta.task} dataset, not light")
        self.light = torch.from_numpy(light_labels(path, f)) * 2 - 1
        self.rows = windows(f, list(range(len(f.episodes))), 0)
        self.first = torch.from_numpy(first_frames(f)[self.rows[:, -1]])

    def markers(self, model: CivilModel) -> torch.Tensor:
        """Normalised by ``model``'s statistics, carried forward where a marker was unseen."""
        f = self.frames
        return carried_forward((f.markers - model.marker_mean) / model.marker_std, f.episodes)


def probe(train: _Side, test: _Side, features: str, epochs: int, seed: int) -> list[dict]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = replace(
        preset("fast", "civil", history=0).model,
        marker_dim=train.frames.meta.marker_dim,
        pooled=features == "pooled",
    )
    model = CivilModel(cfg, with_causal=False)
    Normalisation.fit(train.frames, list(range(len(train.frames.episodes)))).load_into(model)
    train_markers, test_markers = train.markers(model), test.markers(model)
    encoder = ImageEncoder(cfg, cfg.static_size, cfg.static_implicit_dim)

    def errors(
        side: _Side, markers: torch.Tensor, rows: np.ndarray, training: bool
    ) -> torch.Tensor:
        r = torch.from_numpy(rows)
        implicit = torch.zeros(*rows.shape, cfg.static_implicit_dim)
        if features in ("pooled", "keypoints"):
            batch = make_batch(rows)
            static, _ = _images(side.frames, batch.frames, use_mask=True)
            if training:
                static = shift(static, 2, rng)
            implicit = encoder(static)[torch.from_numpy(batch.windows)]
        elif features == "bit":
            implicit[..., 0] = side.light[r]
        f = side.frames
        pred = model.policy_forward(
            f.state[r], markers[r], implicit, torch.zeros(*rows.shape, cfg.ego_dim)
        )
        last = torch.from_numpy(rows[:, -1])
        return ((pred - model.policy_target(f.state[last], f.actions[last])) ** 2).mean(dim=1)

    params = list(model.policy.parameters()) + list(encoder.parameters())
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=1e-4)
    test_first = test.rows[test.first.numpy()]
    out, t0 = [], time.perf_counter()
    for epoch in range(1, epochs + 1):
        model.train()
        encoder.train()
        firsts = []
        for pick in np.array_split(rng.permutation(len(train.rows)), max(1, len(train.rows) // 32)):
            err = errors(train, train_markers, train.rows[pick], True)
            is_first = train.first[pick]
            loss = first_weighted(err, is_first, FIRST_WEIGHT)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if is_first.any():
                firsts.append(float(err[is_first].mean().detach()))
        if epoch % 5 == 0 or epoch == epochs:
            model.eval()
            encoder.eval()
            with torch.no_grad():
                held_out = float(errors(test, test_markers, test_first, False).mean())
            out.append(
                {
                    "features": features,
                    "epoch": epoch,
                    "train_first_mse": float(np.mean(firsts)),
                    "test_first_mse": held_out,
                    "seconds": time.perf_counter() - t0,
                }
            )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("train", type=Path)
    p.add_argument("test", type=Path)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--features", nargs="+", choices=FEATURES, default=list(FEATURES))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    if args.epochs < 1:
        p.error("--epochs must be at least 1")
    torch.set_num_threads(1)
    train, test = _Side(args.train), _Side(args.test)
    rows = []
    for features in args.features:
        rows += probe(train, test, features, args.epochs, args.seed)
    if args.json:
        print(json.dumps({"train": str(args.train), "test": str(args.test), "rows": rows}))
        return 0
    print("| features | epoch | first windows' MSE, train | first windows' MSE, test | seconds |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['features']} | {r['epoch']} | {r['train_first_mse']:.3f}"
            f" | {r['test_first_mse']:.3f} | {r['seconds']:.0f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
