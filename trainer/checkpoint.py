"""model.pt: a state_dict, the configs and the dataset's metadata as plain tensors and JSON.

It loads with ``torch.load(weights_only=True)``: no pickled code is ever executed, and a
file that would need it is refused.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from civil.common.digest import sha256_file
from civil.trainer.config import RetiredSettingError, TrainConfig
from civil.trainer.model import CivilModel

CHECKPOINT_FORMAT = "civil-checkpoint"
CHECKPOINT_VERSION = 3  # 2: spatial-softmax temperatures, grasp statistics; 3: twist, camera pose


class CheckpointError(ValueError):
    """A file that is not a civil checkpoint this version can load."""


@dataclass
class Checkpoint:
    model: CivilModel
    config: TrainConfig
    meta: dict[str, Any]  # dataset metadata: frame rate, cameras, marker dim, method, ...
    history: dict[str, list[float]]
    sha256: str = ""


def save_checkpoint(
    path: Path,
    model: CivilModel,
    config: TrainConfig,
    meta: dict[str, Any],
    history: dict[str, list[float]],
) -> None:
    if config.model != model.cfg:
        raise CheckpointError(
            f"{path}: the config does not describe the model (save the config it was trained with)"
        )
    write_atomic(
        path,
        {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "state_dict": cpu_tensors(model.state_dict()),
            "config_json": json.dumps(config.to_dict()),
            "meta_json": json.dumps(meta),
            "history_json": json.dumps(history),
        },
    )


def cpu_tensors(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A state_dict as plain contiguous CPU tensors, as the files keep them."""
    return {k: v.detach().cpu().contiguous() for k, v in state_dict.items()}


def write_atomic(path: Path, blob: dict[str, Any]) -> None:
    """``torch.save`` to a temporary file beside ``path``, then renamed over it: a reader
    finds the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def read_weights_only(
    path: Path, error: type[Exception], what: str, fmt: str, version: int
) -> dict[str, Any]:
    """``torch.load(weights_only=True)`` of a dict of format ``fmt`` at ``version``, every
    way the file can fail as one line of ``error``; ``what`` names what it should be."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise error(f"{path}: not a {what} (not a zip archive)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise error(f"{path}: needs pickled code to load; refusing (not a {what})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise error(f"{path}: not a {what} ({first})") from None
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        raise error(f"{path}: not a {fmt.replace('-', ' ')}")
    if blob.get("format_version") != version:
        raise error(
            f"{path}: {fmt} format {blob.get('format_version')!r}, this version reads {version}"
        )
    return blob


def load_checkpoint(path: Path) -> Checkpoint:
    path = Path(path)
    blob = read_weights_only(
        path, CheckpointError, "torch checkpoint", CHECKPOINT_FORMAT, CHECKPOINT_VERSION
    )
    try:
        config = TrainConfig.from_dict(json.loads(blob["config_json"]))
    except RetiredSettingError as exc:
        raise CheckpointError(
            f"{path}: {CHECKPOINT_FORMAT} {CHECKPOINT_VERSION} of {exc}"
        ) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{path}: damaged civil checkpoint ({str(exc).splitlines()[0]})"
        ) from None
    try:
        meta = json.loads(blob["meta_json"])
        history = json.loads(blob.get("history_json", "{}"))
        model = CivilModel(config.model, with_causal=config.switches.phase2)
        model.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"{path}: damaged civil checkpoint ({str(exc).splitlines()[0]})"
        ) from None
    model.eval()
    return Checkpoint(
        model=model, config=config, meta=meta, history=history, sha256=sha256_file(path)
    )
