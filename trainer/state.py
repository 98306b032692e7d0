"""The training state: what a training writes after every epoch, so that an interrupted
one goes on where it stopped (``civil-train --resume``).

A fast training on a 2-core CPU takes hours; a state is written atomically next to the
checkpoint (``model.pt.state``) after each epoch of either phase and removed once the
checkpoint is written. It holds the weights, the optimiser and the learning-rate
schedule, the best epoch so far, the history and the random generators, so a resumed
training takes the very steps the uninterrupted one would have taken. Like the
checkpoint it loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from civil.trainer.checkpoint import cpu_tensors, read_weights_only, write_atomic
from civil.trainer.config import TrainConfig

STATE_FORMAT = "civil-training-state"
STATE_VERSION = 1


class StateError(ValueError):
    """A training state that cannot be continued."""


@dataclass
class TrainingState:
    phase: int  # 1 or 2
    epoch: int  # the last finished epoch of ``phase``
    config: TrainConfig  # as trained (bf16 and marker_dim settled)
    data: dict[str, Any]  # what identifies the training data and its split
    model: dict[str, torch.Tensor]  # the weights after ``epoch``
    optimizer: dict[str, Any]
    scheduler: dict[str, Any]
    best_score: float
    best: dict[str, torch.Tensor]  # the weights of the phase's best epoch so far
    history: dict[str, list[float]]
    rng: dict[str, Any]  # the numpy generator's bit-generator state
    torch_rng: torch.Tensor
    seconds: float  # training time up to here


def state_path(checkpoint: Path) -> Path:
    """Where the training that writes ``checkpoint`` keeps its state."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.name + ".state")


def save_state(path: Path, s: TrainingState) -> None:
    blob = {
        "format": STATE_FORMAT,
        "format_version": STATE_VERSION,
        "phase": s.phase,
        "epoch": s.epoch,
        "config_json": json.dumps(s.config.to_dict()),
        "data_json": json.dumps(s.data),
        "model": cpu_tensors(s.model),
        "optimizer": s.optimizer,
        "scheduler": s.scheduler,
        "best_score": s.best_score,
        "best": cpu_tensors(s.best),
        "history_json": json.dumps(s.history),
        "rng_json": json.dumps(s.rng),
        "torch_rng": s.torch_rng,
        "seconds": s.seconds,
    }
    write_atomic(path, blob)


def load_state(path: Path) -> TrainingState:
    blob = read_weights_only(path, StateError, "training state", STATE_FORMAT, STATE_VERSION)
    try:
        return TrainingState(
            phase=int(blob["phase"]),
            epoch=int(blob["epoch"]),
            config=TrainConfig.from_dict(json.loads(blob["config_json"])),
            data=json.loads(blob["data_json"]),
            model=blob["model"],
            optimizer=blob["optimizer"],
            scheduler=blob["scheduler"],
            best_score=float(blob["best_score"]),
            best=blob["best"],
            history=json.loads(blob["history_json"]),
            rng=json.loads(blob["rng_json"]),
            torch_rng=blob["torch_rng"],
            seconds=float(blob["seconds"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise StateError(f"{path}: damaged training state ({str(exc).splitlines()[0]})") from None
