"""A whole training: data, model, both phases (``civil.trainer.phases``), the result.

Runs alone or under ``torchrun`` (DistributedDataParallel: gloo on CPUs, NCCL on GPUs);
on the device ``TrainConfig.device`` names, in bfloat16 where the hardware computes it.
``train(..., phase1_from=checkpoint)`` runs phase 2 alone on a trained model. With a state
path the training writes its state after every epoch and goes on from one it finds.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import astuple, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from civil.trainer.config import TrainConfig
from civil.trainer.data import Frames, Normalisation, episode_frames, load_frames, split_episodes
from civil.trainer.device import Device, mean_across_ranks, rank_and_world
from civil.trainer.features import FeatureCache, encode
from civil.trainer.history import History
from civil.trainer.losses import reached_markers
from civil.trainer.model import CivilModel, Encoders
from civil.trainer.state import TrainingState, load_state, save_state
from civil.trainer.validation import NORM_FRAMES, Validation, recalibrate_norms, validate

if TYPE_CHECKING:
    from civil.trainer.checkpoint import Checkpoint

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int, dict[str, float]], None]


class TrainingError(RuntimeError):
    """Training cannot go on (diverged, wrong data for the method, ...)."""


@dataclass
class TrainResult:
    model: CivilModel  # on the CPU
    config: TrainConfig  # as trained: marker_dim, device and bf16 settled
    history: dict[str, list[float]]
    meta: dict[str, Any]
    train_episodes: list[int]
    val_episodes: list[int]
    seconds: float


@dataclass
class Run:
    """What both phases of one training share."""

    frames: Frames  # on the training's device
    train_eps: list[int]
    val_eps: list[int]
    config: TrainConfig
    device: Device
    rng: np.random.Generator
    history: History
    progress: Progress | None
    t0: float
    state: Path | None = None  # where the state is written after every epoch
    data_id: dict[str, Any] = field(default_factory=dict)
    resumed: TrainingState | None = None  # the state this training went on from
    _reached: torch.Tensor | None = field(default=None, init=False, repr=False)

    def reached(self, model: CivilModel) -> torch.Tensor | None:
        """``reached_markers`` of the frames (computed once) where ``model`` has the gate
        and the method trains markers; None elsewhere."""
        if model.policy.select is None or not self.config.switches.marker_loss:
            return None
        if self._reached is None:
            self._reached = reached_markers(model, self.frames)
        return self._reached

    def frames_of(self, episodes: list[int]) -> np.ndarray:
        return episode_frames(self.frames.episodes, episodes)

    def mean(self, value: float) -> float:
        return mean_across_ranks(value, self.device)

    def resume(
        self,
        phase: int,
        model: CivilModel,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        best: tuple[float, dict],
    ) -> tuple[int, tuple[float, dict]]:
        """The first epoch of ``phase`` to train and the best so far; a resumed state of
        this phase is loaded into the model, the optimiser and the schedule."""
        s = self.resumed
        if s is None or s.phase != phase:
            return 0, best
        model.load_state_dict(s.model)
        opt.load_state_dict(s.optimizer)
        sched.load_state_dict(s.scheduler)
        torch.set_rng_state(s.torch_rng)
        return s.epoch + 1, (s.best_score, s.best)

    def save(
        self,
        phase: int,
        epoch: int,
        model: CivilModel,
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        best: tuple[float, dict],
    ) -> None:
        if self.state is None:
            return
        save_state(
            self.state,
            TrainingState(
                phase=phase,
                epoch=epoch,
                config=self.config,
                data=self.data_id,
                model=model.state_dict(),
                optimizer=opt.state_dict(),
                scheduler=sched.state_dict(),
                best_score=best[0],
                best=best[1],
                history=self.history.as_dict(),
                rng=self.rng.bit_generator.state,
                torch_rng=torch.get_rng_state(),
                seconds=time.perf_counter() - self.t0,
            ),
        )

    def encode_val(self, encoders: Encoders, use_mask: bool) -> FeatureCache | None:
        """``encoders``' features of the validation episodes' frames, unshifted (None
        without validation episodes)."""
        if not self.val_eps:
            return None
        return encode(encoders, self.frames, self.frames_of(self.val_eps), use_mask, self.device)

    def validation(
        self, model: CivilModel, features: FeatureCache | None, fallback: float
    ) -> Validation:
        """The validation errors from the validation frames' ``features``; without
        validation episodes the epoch's training loss (``fallback``) stands in."""
        if not self.val_eps or features is None:
            return Validation(fallback, float("nan"), fallback)
        v = validate(
            model,
            self.frames,
            self.val_eps,
            features,
            self.config.first_window_weight,
            self.reached(model),
        )
        return Validation(*(self.mean(x) for x in astuple(v)))

    def precise_norm(self, encoders: Encoders, pool: np.ndarray, use_mask: bool) -> None:
        """With ``precise_norm``, recompute ``encoders``' BatchNorm statistics over a fixed
        sample of ``pool``, the frames the phase trains on."""
        if self.config.precise_norm:
            sample = np.random.default_rng(self.config.seed).permutation(pool)[:NORM_FRAMES]
            recalibrate_norms(encoders, self.frames, sample, use_mask, self.device)

    def end_epoch(
        self,
        model: CivilModel,
        best: tuple[float, dict],
        phase: int,
        epoch: int,
        val: Validation,
        shown: dict[str, float],
        opt: torch.optim.Optimizer,
        sched: torch.optim.lr_scheduler.LRScheduler,
        keeps: bool = True,
        **losses: float,
    ) -> tuple[float, dict]:
        """Record an epoch, write the training state, report it, and return the best
        (score, state_dict) so far; an epoch that ``keeps`` not is never the best."""
        first = 0 if phase == 1 else self.config.epochs
        if keeps and not (math.isfinite(val.objective) and math.isfinite(val.action_mse)):
            raise TrainingError(
                f"phase {phase} validation is {val.objective} (action MSE {val.action_mse}) "
                f"at epoch {epoch}: training diverged"
            )
        score = val.objective if keeps else float("nan")
        self.history.add(
            epoch=first + epoch,
            phase=phase,
            val_action_mse=val.action_mse,
            val_policy_first=val.first_mse,
            val_policy=val.objective,
            val_select=score,
            val_gate_accuracy=val.gate_accuracy,
            seconds=time.perf_counter() - self.t0,
            **losses,
        )
        if keeps and score < best[0]:
            best = (score, copy.deepcopy(model.state_dict()))
        self.save(phase, epoch, model, opt, sched, best)
        if self.progress:
            total = self.config.epochs if phase == 1 else self.config.phase2_epochs
            self.progress(f"phase {phase}", epoch, total, {**shown, "val": val.action_mse})
        return best


def train(
    data_path: Path,
    config: TrainConfig,
    progress: Progress | None = None,
    init_weights: dict[str, torch.Tensor] | None = None,
    phase1_from: Checkpoint | None = None,
    state: Path | None = None,
) -> TrainResult:
    """Train a model from a dataset; returns the best model by validation objective.

    With ``phase1_from`` (a checkpoint of a method with phase 2, trained on this dataset)
    phase 1 is taken from it as it stands and only the causal encoders are trained anew.

    With ``state`` the training writes its state there after every epoch
    (``civil.trainer.state``) and, if a state is there already, goes on from it: it must
    be of this config (but for ``threads``) and these data. One process only.
    """
    threads = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        return _train(data_path, config, progress, init_weights, phase1_from, state)
    finally:
        torch.set_num_threads(threads)  # the caller's, as it was


def _train(
    data_path: Path,
    config: TrainConfig,
    progress: Progress | None,
    init_weights: dict[str, torch.Tensor] | None,
    phase1_from: Checkpoint | None,
    state: Path | None,
) -> TrainResult:
    from civil.trainer.phases import phase1, phase2  # noqa: PLC0415 (they import Run)

    t0 = time.perf_counter()
    rank, world = rank_and_world()
    if state is not None and world > 1:
        raise TrainingError("a training state is kept for one process, not under torchrun")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, rank])
    device = Device.resolve(config.device, config.bf16)
    config = replace(config, device=device.kind, bf16=device.bf16)  # the checkpoint says which
    log.info("training on %s", device.describe())
    frames = load_frames(data_path, config.demos, config.play)
    frames = frames.at_sizes(config.model.static_size, config.model.ego_size)
    meta = frames.meta
    if config.model.marker_dim != meta.marker_dim:
        config = replace(config, model=replace(config.model, marker_dim=meta.marker_dim))
    config = config.settled_first_window_weight(config.model.markers)
    train_eps, val_eps = split_episodes(len(frames.episodes), config.val_fraction, config.seed)
    history = History()
    # a SHA-256 of the whole dataset, needed only where a training state is kept
    data_id = _data_id(frames, train_eps, val_eps) if state is not None else {}
    resumed = _resumed(state, config, data_id)
    if resumed is not None:
        history = History.from_dict(resumed.history)
        rng.bit_generator.state = resumed.rng
        t0 -= resumed.seconds
    if phase1_from is not None:  # a resumed state's history holds phase 1's rows already
        model = _phase1_of(
            phase1_from, config, meta.task, train_eps, history if resumed is None else History()
        )
    else:
        model = CivilModel(config.model, with_causal=config.switches.phase2)
        Normalisation.fit(frames, train_eps).load_into(model)
        if init_weights is not None:
            _load_torchvision(model, init_weights)
    model = model.to(device.torch)
    if device.bf16:
        model = model.to(memory_format=torch.channels_last)
    run = Run(
        frames.to(device.torch), train_eps, val_eps, config, device, rng, history, progress,
        t0, state, data_id, resumed,
    )  # fmt: skip
    if resumed is not None and resumed.phase == 2:
        model.load_state_dict(resumed.model)  # phase 1 was done
    elif phase1_from is None:
        phase1(model, run)
    if config.switches.phase2 and config.phase2_epochs > 0:
        phase2(model, run)
    model = model.cpu().eval()
    out_meta = {
        "task": meta.task,
        "frame_rate_hz": meta.frame_rate_hz,
        "cameras": {k: v.__dict__ for k, v in meta.cameras.items()},
        "camera_names": ["static", "ego"],
        "marker_dim": meta.marker_dim,
        "marked": list(meta.marked),
        "relevant": list(meta.relevant),
        "method": config.method,
        "history": config.model.history,
        "dataset": str(data_path),
        "train_episodes": train_eps,
        "val_episodes": val_eps,
        "play_episodes": len(frames.play),
        "world_size": world,
        "trained_on": device.describe(),
    }
    if phase1_from is not None:  # phase 2 may have seen more play than phase 1 did
        out_meta["phase1"] = {
            k: phase1_from.meta.get(k) for k in ("dataset", "play_episodes", "world_size")
        }
    return TrainResult(
        model, config, history.as_dict(), out_meta, train_eps, val_eps, time.perf_counter() - t0
    )


def _data_id(frames: Frames, train_eps: list[int], val_eps: list[int]) -> dict[str, Any]:
    """What a training state must have been trained on to be continued on ``frames``: the
    episodes, the split, and a SHA-256 of every tensor's content (images, masks, states,
    markers, actions)."""
    return {
        "task": frames.meta.task,
        "episodes": [list(e) for e in frames.episodes],
        "play": [list(e) for e in frames.play],
        "train_episodes": list(train_eps),
        "val_episodes": list(val_eps),
        "sha256": {k: _digest(getattr(frames, k)) for k in Frames.TENSORS},
    }


def _digest(t: torch.Tensor) -> str:
    return hashlib.sha256(t.contiguous().numpy().tobytes()).hexdigest()


def _resumed(
    path: Path | None, config: TrainConfig, data_id: dict[str, Any]
) -> TrainingState | None:
    """The state at ``path`` to go on from (None: none there), refused unless it is of
    ``config`` and these data."""
    if path is None or not Path(path).exists():
        return None
    s = load_state(path)
    if replace(s.config, threads=config.threads) != config:
        raise TrainingError(
            f"{path}: the training state is of another recipe than this command's; "
            "give the same options or delete it"
        )
    if s.data != data_id:
        raise TrainingError(
            f"{path}: the training state was trained on other data or another split; "
            "delete it to train on these"
        )
    log.info("going on from %s: phase %d, epoch %d done", path, s.phase, s.epoch)
    return s


def _load_torchvision(model: CivilModel, init_weights: dict[str, torch.Tensor]) -> None:
    if model.cfg.encoder != "resnet18":
        raise TrainingError("--init-weights needs the resnet18 encoder (the paper preset)")
    for enc in (model.encoders.static, model.encoders.ego):
        missing = enc.net.load_torchvision(init_weights)
        if missing:
            raise TrainingError(
                f"--init-weights is not a torchvision ResNet-18 state_dict: missing {missing[:3]}"
            )


def _phase1_of(
    ck: Checkpoint, config: TrainConfig, task: str, train_eps: list[int], history: History
) -> CivilModel:
    """The model of ``ck`` with its phase 1 (f_psi, the policy, the normalisation) kept,
    refused unless it was trained the way ``config`` says on this dataset's episodes."""
    if not config.switches.phase2:
        raise TrainingError(f"method {config.method} has no phase 2 to train anew")
    if ck.config.method != config.method or ck.config.model != config.model:
        raise TrainingError(
            f"the checkpoint is a {ck.config.method} model of another shape than this "
            f"{config.method} config asks for"
        )
    if ck.meta.get("task") != task or ck.meta.get("train_episodes") != train_eps:
        raise TrainingError(
            "the checkpoint was not trained on this dataset's episodes "
            f"(task {ck.meta.get('task')!r}, not {task!r}, or another split)"
        )
    recorded = History.from_dict(ck.history)  # an older checkpoint's missing columns: NaN
    for k, column in recorded.__dict__.items():
        getattr(history, k).extend(
            x for x, ph in zip(column, recorded.phase, strict=True) if ph == 1
        )
    return ck.model
