"""Training curves as a PNG next to the checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_history(history: dict[str, list[float]], path: Path, title: str) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    epoch = np.asarray(history["epoch"])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for key, label in (
        ("train_policy", "L_policy (train)"),
        ("train_explicit", "L_explicit (train)"),
        ("train_causal", "L_causal (train)"),
        ("train_policy_match", "L_match (train)"),
        ("train_policy_first", "first windows' MSE (train)"),
        ("val_action_mse", "action MSE (validation)"),
        ("val_policy_first", "first windows' MSE (validation)"),
    ):
        y = np.asarray(history.get(key, [np.nan] * len(epoch)), dtype=float)
        if np.isfinite(y).any():
            ax.plot(epoch, y, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("epoch (phase 1, then phase 2)")
    ax.set_ylabel("loss (normalised units)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
