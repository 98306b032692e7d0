"""``civil-train``: train the causal encoders, the policy transformer and the action network.

    civil-train DATA.hdf5 --method civil|bc|explicit|implicit --preset fast|paper --out model.pt
                [--epochs N] [--seed S] [--demos N [--play M]] [--set section.field=value ...]
    civil-train DATA.hdf5 --phase2-from model.pt --out new.pt [--phase2-epochs N]

A preset is a named recipe (``civil.trainer.config.RECIPES``); every published number
names the one that made it. ``--set`` reaches any other field of the training
(``train.*``) or model (``model.*``) config; the checkpoint then records the recipe as
``custom``. ``--phase2-from`` keeps a trained model's phase 1 (f_psi and the policy) and
trains its causal encoders anew, with the checkpoint's recipe.

After every epoch the training writes its state to ``OUT.state`` and removes it once
``OUT`` is written; ``--resume`` goes on from a state an interrupted run of the same
command left. The dataset must first pass ``civil-data check`` (shapes, dtypes, NaN,
physical bounds, empty episodes); the first problem found is one line and exit 2.
Under ``torchrun --nproc_per_node N -m civil.trainer ...`` it trains with
DistributedDataParallel and rank 0 writes the checkpoint.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import replace
from pathlib import Path

from civil.dataset.format import DatasetError, check
from civil.trainer.config import DEVICES, METHODS, PRESETS, TrainConfig, preset, with_settings

# What --set may change with --phase2-from; the rest of the recipe is the checkpoint's.
PHASE2_SETTINGS = (
    "train.phase2_epochs",
    "train.batch_windows",
    "train.feature_shifts",
    "train.bf16",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="civil-train",
        description="Train a CIVIL policy (or a baseline) from a dataset.",
        epilog="Any other setting: --set train.FIELD=VALUE or --set model.FIELD=VALUE "
        "(fields of civil.trainer.config.TrainConfig and ModelConfig; docs/decisions.md).",
    )
    p.add_argument("data", type=Path, help="dataset written by civil-collect")
    p.add_argument("--method", choices=METHODS, default="civil")
    p.add_argument("--preset", choices=PRESETS, default="fast", help="the named recipe")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (model.pt)")
    p.add_argument(
        "--epochs",
        type=int,
        help="phase-1 epochs; the recipe's encoder and phase-2 epochs scale with it",
    )
    p.add_argument("--phase2-epochs", type=int, help="phase-2 epochs (default: the recipe's)")
    p.add_argument("--seed", type=int, help="default 0 (with --phase2-from: the checkpoint's)")
    p.add_argument("--demos", type=int, default=0, help="the first N demonstrations (0: all)")
    p.add_argument(
        "--play", type=int, help="play episodes (default: as many as --demos; all without it)"
    )
    p.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="change one setting of the recipe (repeatable)",
    )
    p.add_argument("--init-weights", type=Path, help="a torchvision ResNet-18 state_dict file")
    p.add_argument(
        "--phase2-from", type=Path, help="a trained civil/implicit checkpoint: new phase 2"
    )
    p.add_argument("--device", choices=DEVICES, help="default auto: CUDA where there is one")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's choice)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--resume", action="store_true", help="go on from OUT.state")
    return p


def recipe(args: argparse.Namespace) -> TrainConfig:
    """The training config a command line asks for (without --phase2-from)."""
    base = preset(args.preset, args.method)
    changes: dict = {"seed": args.seed or 0, "threads": args.threads}
    if args.device is not None:
        changes["device"] = args.device
    if args.demos:
        changes["demos"] = args.demos
        changes["play"] = args.demos if args.play is None else args.play
    elif args.play is not None:
        raise ValueError("--play goes with --demos or --phase2-from")
    if args.epochs is not None:
        changes["epochs"] = args.epochs
        for key in ("encoder_epochs", "phase2_epochs"):
            if getattr(base, key):
                changes[key] = max(1, round(args.epochs * getattr(base, key) / base.epochs))
    if args.phase2_epochs is not None:
        changes["phase2_epochs"] = args.phase2_epochs
    cfg = replace(base, **changes)
    custom = with_settings(cfg, args.settings)
    return custom


def phase2_recipe(args: argparse.Namespace, trained: TrainConfig) -> TrainConfig:
    """The checkpoint's recipe with what the command line may change about phase 2."""
    parser = build_parser()
    allowed = {"data", "out", "phase2_from", "no_progress", "phase2_epochs", "threads"}
    allowed |= {"device", "seed", "play", "resume", "settings"}
    given = [
        "--" + k.replace("_", "-")
        for k, v in vars(args).items()
        if k not in allowed and v != parser.get_default(k)
    ]
    if given:
        raise ValueError(
            f"--phase2-from takes the recipe from the checkpoint; {', '.join(given)} cannot change it"
        )
    for item in args.settings:
        if item.partition("=")[0].strip() not in PHASE2_SETTINGS:
            raise ValueError(
                f"--phase2-from: --set {item} cannot change the checkpoint's recipe; "
                f"only {', '.join(PHASE2_SETTINGS)}"
            )
    if args.seed is not None and args.seed != trained.seed:
        raise ValueError(
            f"--phase2-from: the checkpoint was trained with --seed {trained.seed}, which "
            "chose its validation episodes; give that seed or none"
        )
    changes: dict = {"threads": args.threads}
    for key, value in (
        ("phase2_epochs", args.phase2_epochs),
        ("play", args.play),
        ("device", args.device),
    ):
        if value is not None:
            changes[key] = value
    return with_settings(replace(trained, **changes), args.settings)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from civil.trainer.checkpoint import CheckpointError  # noqa: PLC0415
    from civil.trainer.train import TrainingError  # noqa: PLC0415

    try:
        return _run(args)
    except (DatasetError, TrainingError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"civil-train: {exc}", file=sys.stderr)
        return 2


def check_data(path: Path) -> None:
    """Refuse a dataset that ``civil-data check`` refuses, before anything trains: its
    first problem, and how many more there are, as one line (``DatasetError``)."""
    problems = check(path)
    if not problems:
        return
    first = problems[0] if problems[0].startswith(str(path)) else f"{path}: {problems[0]}"
    more = len(problems) - 1
    if more:
        first += f" (and {more} more problem{'s' if more > 1 else ''}: civil-data check {path})"
    raise DatasetError(first)


def _init_weights(path: Path | None) -> dict | None:
    import torch  # noqa: PLC0415

    from civil.trainer.train import TrainingError  # noqa: PLC0415

    if path is None:
        return None
    if not path.is_file():
        raise FileNotFoundError(f"--init-weights {path}: no such file")
    try:
        init = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise TrainingError(
            f"--init-weights {path}: not a loadable state_dict ({type(exc).__name__})"
        ) from None
    if not isinstance(init, dict):
        raise TrainingError(f"--init-weights {path}: not a state_dict")
    return init


def _run(args: argparse.Namespace) -> int:
    import torch  # noqa: PLC0415

    from civil.trainer.checkpoint import load_checkpoint, save_checkpoint  # noqa: PLC0415
    from civil.trainer.device import Device, init_distributed  # noqa: PLC0415
    from civil.trainer.history import History  # noqa: PLC0415
    from civil.trainer.plot import plot_history  # noqa: PLC0415
    from civil.trainer.state import state_path  # noqa: PLC0415
    from civil.trainer.train import train  # noqa: PLC0415

    phase1_from = None
    if args.phase2_from is not None:
        phase1_from = load_checkpoint(args.phase2_from)
        config = phase2_recipe(args, phase1_from.config)
    else:
        config = recipe(args)
    Device.resolve(config.device, config.bf16)  # a device that is not there: before the data
    check_data(args.data)
    init = _init_weights(args.init_weights)
    distributed = init_distributed()
    rank = torch.distributed.get_rank() if distributed else 0
    state = None if distributed else state_path(args.out)
    if distributed and args.resume:
        raise ValueError("--resume: a training state is kept for one process, not under torchrun")
    if state is not None and state.exists():
        if not args.resume:
            raise ValueError(
                f"{state}: an interrupted training's state; --resume goes on from it, "
                "or delete it to start afresh"
            )
        print(f"civil-train: going on from {state}", file=sys.stderr)
    progress = None if args.no_progress or rank != 0 else _progress_bar()
    result = train(
        args.data, config, progress=progress, init_weights=init, phase1_from=phase1_from,
        state=state,
    )  # fmt: skip
    if progress is not None:
        progress.close()
    if rank == 0:
        save_checkpoint(args.out, result.model, result.config, result.meta, result.history)
        if state is not None:
            state.unlink(missing_ok=True)  # the checkpoint has it all now
        name = f"{config.method} ({config.preset}) on {args.data.name}"
        plot_history(result.history, args.out.with_suffix(".png"), name)
        h = result.history
        kept = History.from_dict(h).kept()
        gate = h["val_gate_accuracy"][kept]
        print(
            f"{args.out}: {config.method}/{config.preset} on {result.meta['trained_on']}, "
            f"{result.seconds:.0f} s, kept epoch {h['epoch'][kept]} (phase {h['phase'][kept]}):"
            f" validation action MSE {h['val_action_mse'][kept]:.4f}, first windows "
            f"{h['val_policy_first'][kept]:.4f}"
            + (f", gate on the reached marker {gate:.0%}" if math.isfinite(gate) else "")
        )
    if distributed:
        torch.distributed.destroy_process_group()
    return 0


class _progress_bar:  # noqa: N801 (a callable object used like a function)
    """A tqdm bar over all epochs of both phases, with the latest losses."""

    def __init__(self) -> None:
        from tqdm import tqdm  # noqa: PLC0415

        self._tqdm = tqdm
        self._bar = None
        self._phase = ""

    def __call__(self, phase: str, epoch: int, total: int, losses: dict[str, float]) -> None:
        if phase != self._phase:
            if self._bar is not None:
                self._bar.close()
            # a resumed training's first epoch here need not be 0
            self._bar = self._tqdm(total=total, initial=epoch, desc=phase, unit="epoch")
            self._phase = phase
        self._bar.update(1)
        self._bar.set_postfix({k: f"{v:.4f}" for k, v in losses.items()})

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


if __name__ == "__main__":
    sys.exit(main())
