"""How well a checkpoint's encoders locate the marked objects, per kind of frame.

    python -m civil.analysis.feature_error MODEL.pt DATA.hdf5 [--play N] [--json]

For the training demonstrations, the validation demonstrations and the play episodes
(objects placed from the test distribution, so mostly in regions the demonstrations never
show), it reports the error of the explicit features' positions against the marker
readings (median and 90th percentile, mm, camera frame) from the phase-1 encoders f_psi on
masked images and from the causal encoders c_lambda on unmasked ones (what the robot
runs), and L_causal, the normalised MSE between the two encoders' features, with per
feature group (explicit, static implicit, ego) the share of f_psi's spread over the frames
that c_lambda reproduces (its R^2 against f_psi). It also gives, per
split, the R^2 of f_psi's explicit positions against the readings (x y z of each marker,
camera frame): 1 is exact, 0 no better than the training mean.

These are recorded frames. The frames of a model's own rollouts can differ from them: a
pick model whose explicit error was 16-24 mm here was 150 mm off in closed loop. For the
error in closed loop, run ``civil.analysis.distractor`` on the exported model (its
``marker_error_mm_median``). Play episodes that a model drove (their ``driven_by``
attribute; the tag research-r30's ``bench/onpolicy_play.py`` recorded them) are reported
apart, as ``rollouts``; ``--play N`` loads N play episodes instead of the
number the checkpoint trained on (-1: all), so a model can be measured on rollouts it
never saw.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from civil.dataset.format import Dataset
from civil.trainer.checkpoint import load_checkpoint
from civil.trainer.data import Frames, episode_frames, load_frames
from civil.trainer.images import frame_images
from civil.trainer.model import Encoders

GROUPS = ("explicit", "implicit", "ego")  # the encoders' outputs, in order


def features(
    enc: Encoders, frames: Frames, idx: np.ndarray, use_mask: bool
) -> tuple[torch.Tensor, ...]:
    """The encoders' features of frames ``idx`` (masked images y' or unmasked y), 256
    frames at a time."""
    out = []
    for i in range(0, len(idx), 256):
        s, e = frame_images(frames, idx[i : i + 256], use_mask)
        with torch.no_grad():
            out.append(enc(s, e))
    return tuple(torch.cat(parts) for parts in zip(*out, strict=True))


def position_error_mm(explicit: torch.Tensor, markers: torch.Tensor, model) -> np.ndarray:
    """Per seen (frame, marker): the distance (mm) between predicted and read positions."""
    b = explicit * model.marker_std + model.marker_mean
    errs = []
    for i in range(markers.shape[1] // 6):
        sl = slice(6 * i, 6 * i + 3)
        seen = ~torch.isnan(markers[:, sl]).any(dim=1)
        errs.append((b[seen, sl] - markers[seen, sl]).norm(dim=1))
    return torch.cat(errs).numpy() * 1000


def position_r2(explicit: torch.Tensor, markers: torch.Tensor, model) -> list[float]:
    """Per marker and axis (x y z), 1 - MSE / variance of the readings, over seen frames."""
    b = (explicit * model.marker_std + model.marker_mean).numpy()
    m = markers.numpy()
    out = []
    for i in range(m.shape[1] // 6):
        for d in range(6 * i, 6 * i + 3):
            seen = ~np.isnan(m[:, d])
            var = m[seen, d].var()
            out.append(float(1 - ((b[seen, d] - m[seen, d]) ** 2).mean() / var) if var > 0 else 0.0)
    return out


def driven_play(path: Path, n: int) -> list[bool]:
    """Of the first ``n`` play episodes (load_frames' order), which a model drove."""
    with Dataset(path) as ds:
        return ["driven_by" in ds.group(name, play=True).attrs for name in ds.names(play=True)[:n]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m civil.analysis.feature_error", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("checkpoint", type=Path)
    p.add_argument("data", type=Path)
    p.add_argument(
        "--play",
        type=int,
        default=None,
        help="play episodes to load (default: as many as the checkpoint trained on; -1: all)",
    )
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    ck = load_checkpoint(args.checkpoint)
    model = ck.model.eval()
    cfg = ck.config
    frames = load_frames(args.data, cfg.demos, cfg.play if args.play is None else args.play)
    driven = driven_play(args.data, len(frames.play))
    splits = {
        "train demos": episode_frames(frames.episodes, ck.meta["train_episodes"]),
        "val demos": episode_frames(frames.episodes, ck.meta["val_episodes"]),
        "play": episode_frames(frames.play, [i for i, d in enumerate(driven) if not d]),
        "rollouts": episode_frames(frames.play, [i for i, d in enumerate(driven) if d]),
    }
    rows = {}
    for name, idx in splits.items():
        if len(idx) == 0:
            continue
        markers = frames.markers[torch.from_numpy(idx)]
        phase1 = features(model.encoders, frames, idx, use_mask=cfg.switches.masked_phase1)
        row = {"frames": len(idx)}
        runs = [("f_psi", phase1)]
        if model.causal is not None:
            causal = features(model.causal, frames, idx, use_mask=False)
            runs.append(("c_lambda", causal))
            row["l_causal"] = float(
                sum(torch.mean((a - b) ** 2) for a, b in zip(phase1, causal, strict=True)) / 3
            )
            # Per feature group, how much of f_psi's spread over these frames c_lambda
            # reproduces (1: all, 0: no better than f_psi's mean over them).
            for group, a, b in zip(GROUPS, phase1, causal, strict=True):
                var = float(a.var(dim=0).sum())
                err = float(((a - b) ** 2).mean(dim=0).sum())
                row[f"c_lambda_r2_{group}"] = 1 - err / var if var > 0 else float("nan")
        row["f_psi_r2_xyz"] = position_r2(phase1[0], markers, model)
        for enc_name, feats in runs:
            err = position_error_mm(feats[0], markers, model)
            row[f"{enc_name}_median_mm"] = float(np.median(err)) if len(err) else float("nan")
            row[f"{enc_name}_p90_mm"] = float(np.percentile(err, 90)) if len(err) else float("nan")
        rows[name] = row
    if args.json:
        print(json.dumps({"checkpoint": str(args.checkpoint), "splits": rows}))
        return 0
    cols = ["frames", *(f"{e}_{s}_mm" for e in ("f_psi", "c_lambda") for s in ("median", "p90"))]
    cols += ["l_causal", *(f"c_lambda_r2_{g}" for g in GROUPS)]
    print("| frames of | " + " | ".join(cols) + " |")
    print("|---|" + "---:|" * len(cols))
    for name, r in rows.items():
        print(
            f"| {name} | "
            + " | ".join(
                f"{r[c]:.3g}" if isinstance(r.get(c), float) else str(r.get(c, "-")) for c in cols
            )
            + " |"
        )
    print("\nR^2 of f_psi's explicit positions (x y z per marker):")
    for name, r in rows.items():
        print(f"{name}: " + " ".join(f"{v:.2f}" for v in r["f_psi_r2_xyz"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
