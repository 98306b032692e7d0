"""``civil-train``: train the causal encoders, the policy transformer and the action network.

    civil-train DATA.hdf5 --method civil|bc|explicit|implicit --preset fast|paper --out model.pt
                [--epochs N] [--phase2-epochs N] [--seed S] [--init-weights FILE]
                [--demos N [--play M]] [--causal-loss mse|standardised]
    civil-train DATA.hdf5 --phase2-from model.pt --out new.pt [--phase2-epochs N]
                [--causal-loss mse|standardised] [--phase2-select action|features]

``--phase2-from`` keeps a trained model's phase 1 (f_psi and the policy) and trains its
causal encoders anew, with the recipe of the checkpoint but for the phase-2 options given.

After every epoch the training writes its state to ``OUT.state`` (weights, optimiser,
schedule, best epoch, history, random generators) and removes it once ``OUT`` is
written. ``--resume`` goes on from a state an interrupted run of the same command left
(and starts afresh if there is none); without it an existing state is refused rather
than overwritten.

Under ``torchrun --nproc_per_node N -m civil.trainer ...`` it trains with
DistributedDataParallel and rank 0 writes the checkpoint.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from civil.dataset.format import DatasetError
from civil.trainer.config import (
    ACTION_SPACES,
    CAUSAL_LOSSES,
    METHODS,
    PHASE2_SELECTIONS,
    PRESETS,
    READOUTS,
    TrainConfig,
    preset,
)

# What --phase2-from may change; every other recipe option comes from the checkpoint.
PHASE2_OPTIONS = (
    "phase2_epochs",
    "causal_loss",
    "phase2_policy_weight",
    "phase2_select",
    "batch",
    "threads",
    "no_bf16",
    "seed",
    "play",
    "resume",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="civil-train", description="Train a CIVIL policy (or a baseline) from a dataset."
    )
    p.add_argument("data", type=Path, help="dataset written by civil-collect")
    p.add_argument("--method", choices=METHODS, default="civil")
    p.add_argument("--preset", choices=PRESETS, default="fast")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (model.pt)")
    p.add_argument(
        "--epochs",
        type=int,
        help="phase-1 epochs (default: the preset's, fast 100, paper 500; phase 2 scales "
        "with it unless given)",
    )
    p.add_argument("--phase2-epochs", type=int)
    p.add_argument("--batch", type=int, help="windows (phase 1) or frames (phase 2) per batch")
    p.add_argument(
        "--chunk",
        type=int,
        help="consecutive windows of one demonstration per chunk in phase 1 (default: the "
        "preset's, fast 4, paper 16); a batch shows --batch / --chunk demonstrations",
    )
    p.add_argument("--seed", type=int, help="default 0 (with --phase2-from: the checkpoint's)")
    p.add_argument(
        "--demos",
        type=int,
        default=0,
        help="train on the first N demonstrations of the file and up to as many play episodes (0: all)",
    )
    p.add_argument(
        "--play",
        type=int,
        help="play episodes to use with --demos (default: up to as many), or in phase 2"
        " with --phase2-from (default: the checkpoint's number)",
    )
    p.add_argument(
        "--init-weights", type=Path, help="a torchvision ResNet-18 state_dict file (paper preset)"
    )
    p.add_argument(
        "--action-space",
        choices=ACTION_SPACES,
        help="what the action network predicts (default: the preset's, cartesian)",
    )
    p.add_argument(
        "--history",
        type=int,
        help="past timesteps the policy sees besides the current one (default: the preset's, 4)",
    )
    p.add_argument(
        "--absolute-markers",
        action="store_true",
        help="the explicit token sees phi_explicit only, not the markers relative to the hand",
    )
    p.add_argument(
        "--detach-explicit",
        action=argparse.BooleanOptionalAction,
        help="whether the policy's loss stays off the explicit features, which only "
        "L_explicit then trains (default: the preset's; fast yes, paper no)",
    )
    p.add_argument(
        "--causal-loss",
        choices=CAUSAL_LOSSES,
        help="L_causal: every feature's squared error alike (mse, the preset's), or each "
        "divided by the feature's variance under f_psi (standardised)",
    )
    p.add_argument(
        "--phase2-policy-weight",
        type=float,
        help="weight of L_match in phase 2: the frozen policy's output on the causal "
        "features against its output on f_psi's of the masked images (default 0: the paper's phase 2)",
    )
    p.add_argument(
        "--precise-norm",
        action=argparse.BooleanOptionalAction,
        help="whether each validation first recomputes the BatchNorm running statistics "
        "over the training frames (default: the preset's)",
    )
    p.add_argument(
        "--pooled",
        action=argparse.BooleanOptionalAction,
        help="whether the small CNN's head also sees the batch-normalised global average "
        "of its last feature map (default: the preset's, yes)",
    )
    p.add_argument(
        "--explicit-from-keypoints",
        action=argparse.BooleanOptionalAction,
        help="with --pooled, whether the explicit features come from the keypoints alone, "
        "in a head of their own (default: the preset's, yes; no: one head for both kinds)",
    )
    p.add_argument(
        "--marker-tokens",
        action=argparse.BooleanOptionalAction,
        help="whether each marked object gets an explicit token of its own (default: the "
        "preset's, no: one token for all of them)",
    )
    p.add_argument(
        "--marker-select",
        action=argparse.BooleanOptionalAction,
        help="whether the explicit token holds one marker's reading, chosen by a softmax over "
        "the markers computed from the implicit features (default: the preset's; fast: yes "
        "for civil and explicit, no for bc and implicit; --no-marker-select also turns off "
        "what teaches the gate)",
    )
    p.add_argument(
        "--select-mixture",
        action=argparse.BooleanOptionalAction,
        help="with --marker-select, whether its gate learns as a mixture of experts over the "
        "markers and the chosen marker's row alone is fed (default: the preset's; fast: yes "
        "with the gate)",
    )
    p.add_argument(
        "--select-target-weight",
        type=float,
        help="with --marker-select, the weight of the gate's cross-entropy against the marker "
        "each demonstration reached (default: the preset's; fast: 1 with the gate)",
    )
    p.add_argument(
        "--route-by-label",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --select-mixture and --select-target-weight, train each window's policy on "
        "the expert of the marker its demonstration reached alone (default: off, the gate's mix)",
    )
    p.add_argument(
        "--readout",
        choices=READOUTS,
        help="what the action network reads: the mean of the last step's tokens, or a query "
        "token of its own (default: the preset's, mean)",
    )
    p.add_argument(
        "--first-window-weight",
        type=float,
        help="weight in L_policy of each demonstration's first window, where only the "
        "images say where to go (default 1: every window alike)",
    )
    p.add_argument(
        "--phase1-play-frames",
        type=int,
        help="play frames added to each phase-1 batch for L_explicit alone, so that f_psi "
        "learns the markers beyond the demonstrations' states (default: the preset's, fast "
        "24, paper 0: demonstrations only)",
    )
    p.add_argument(
        "--phase2-select",
        choices=PHASE2_SELECTIONS,
        help="how phase 2 chooses its epoch: the validation action MSE through the causal "
        "encoders (action, the preset's), or L_causal + L_explicit on the validation "
        "demonstrations' frames (features)",
    )
    p.add_argument(
        "--phase2-from",
        type=Path,
        help="a trained civil/implicit checkpoint: keep its phase 1, train the causal encoders anew",
    )
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    p.add_argument("--no-bf16", action="store_true", help="train in float32")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--resume",
        action="store_true",
        help="go on from OUT.state, the state an interrupted training of this command left "
        "(starts afresh if there is none)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    import torch  # noqa: PLC0415

    from civil.trainer.checkpoint import (  # noqa: PLC0415
        CheckpointError,
        load_checkpoint,
        save_checkpoint,
    )
    from civil.trainer.plot import plot_history  # noqa: PLC0415
    from civil.trainer.state import state_path  # noqa: PLC0415
    from civil.trainer.train import TrainingError, init_distributed, train  # noqa: PLC0415

    try:
        overrides: dict = {
            "seed": args.seed or 0,
            "bf16": not args.no_bf16,
            "threads": args.threads,
        }
        if args.demos:
            overrides["demos"] = args.demos
            overrides["play"] = args.demos if args.play is None else args.play
        elif args.play is not None and args.phase2_from is None:
            raise ValueError("--play goes with --demos or --phase2-from")
        if args.batch is not None:
            overrides["batch_windows"] = args.batch
        if args.chunk is not None:
            overrides["chunk"] = args.chunk
        if args.action_space is not None:
            overrides["action_space"] = args.action_space
        if args.history is not None:
            overrides["history"] = args.history
        if args.absolute_markers:
            overrides["relative_markers"] = False
        if args.detach_explicit is not None:
            overrides["detach_explicit"] = args.detach_explicit
        base = preset(args.preset, args.method)
        if args.epochs is not None:
            overrides["epochs"] = args.epochs
            overrides["phase2_epochs"] = (
                max(1, round(args.epochs * base.phase2_epochs / base.epochs))
                if base.phase2_epochs
                else 0
            )
        if args.phase2_epochs is not None:
            overrides["phase2_epochs"] = args.phase2_epochs
        if args.causal_loss is not None:
            overrides["causal_loss"] = args.causal_loss
        if args.phase2_policy_weight is not None:
            overrides["phase2_policy_weight"] = args.phase2_policy_weight
        if args.first_window_weight is not None:
            overrides["first_window_weight"] = args.first_window_weight
        if args.select_target_weight is not None:
            overrides["select_target_weight"] = args.select_target_weight
        if args.route_by_label is not None:
            overrides["route_by_label"] = args.route_by_label
        if args.precise_norm is not None:
            overrides["precise_norm"] = args.precise_norm
        if args.pooled is not None:
            overrides["pooled"] = args.pooled
        if args.explicit_from_keypoints is not None:
            overrides["explicit_from_keypoints"] = args.explicit_from_keypoints
        if args.marker_tokens is not None:
            overrides["marker_tokens"] = args.marker_tokens
        if args.readout is not None:
            overrides["readout"] = args.readout
        if args.marker_select is not None:
            overrides["marker_select"] = args.marker_select
        if args.select_mixture is not None:
            overrides["select_mixture"] = args.select_mixture
        if args.phase2_select is not None:
            overrides["phase2_select"] = args.phase2_select
        if args.phase1_play_frames is not None:
            overrides["phase1_play_frames"] = args.phase1_play_frames
        phase1_from = None
        if args.phase2_from is not None:
            phase1_from = load_checkpoint(args.phase2_from)
            config = _phase2_config(args, phase1_from.config)
        else:
            config = preset(args.preset, args.method, **overrides)
        init = None
        if args.init_weights is not None:
            if not args.init_weights.is_file():
                raise FileNotFoundError(f"--init-weights {args.init_weights}: no such file")
            try:
                init = torch.load(args.init_weights, map_location="cpu", weights_only=True)
            except Exception as exc:
                raise TrainingError(
                    f"--init-weights {args.init_weights}: not a loadable state_dict ({type(exc).__name__})"
                ) from None
            if not isinstance(init, dict):
                raise TrainingError(f"--init-weights {args.init_weights}: not a state_dict")
        distributed = init_distributed()
        rank = torch.distributed.get_rank() if distributed else 0
        state = None if distributed else state_path(args.out)
        if distributed and args.resume:
            raise ValueError(
                "--resume: a training state is kept for one process, not under torchrun"
            )
        if state is not None and state.exists():
            if not args.resume:
                raise ValueError(
                    f"{state}: an interrupted training's state; --resume goes on from it, "
                    "or delete it to start afresh"
                )
            print(f"civil-train: going on from {state}", file=sys.stderr)
        progress = None if args.no_progress or rank != 0 else _progress_bar()
        result = train(
            args.data,
            config,
            progress=progress,
            init_weights=init,
            phase1_from=phase1_from,
            state=state,
        )
        if progress is not None:
            progress.close()
        if rank == 0:
            save_checkpoint(args.out, result.model, result.config, result.meta, result.history)
            if state is not None:
                state.unlink(missing_ok=True)  # the checkpoint has it all now
            plot_history(
                result.history,
                args.out.with_suffix(".png"),
                f"{args.method} ({args.preset}) on {args.data.name}",
            )
            h = result.history
            last = h["phase"][-1]  # the last phase's best epoch is the one kept
            kept = min(
                (
                    i
                    for i, v in enumerate(h["val_select"])
                    if h["phase"][i] == last and math.isfinite(v)
                ),
                key=lambda i: h["val_select"][i],
                default=len(h["phase"]) - 1,
            )
            print(
                f"{args.out}: {config.method}/{config.preset}, {result.seconds:.0f} s, kept epoch"
                f" {h['epoch'][kept]} (phase {h['phase'][kept]}): validation action MSE"
                f" {h['val_action_mse'][kept]:.4f}, first windows {h['val_policy_first'][kept]:.4f}"
                + (
                    f", gate on the reached marker {gate:.0%}"
                    if math.isfinite(gate := h["val_gate_accuracy"][kept])
                    else ""
                )
            )
        if distributed:
            torch.distributed.destroy_process_group()
    except (DatasetError, TrainingError, CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"civil-train: {exc}", file=sys.stderr)
        return 2
    return 0


def _phase2_config(args: argparse.Namespace, trained: TrainConfig) -> TrainConfig:
    """The checkpoint's recipe with the phase-2 options of the command line."""
    from dataclasses import replace  # noqa: PLC0415

    parser = build_parser()
    given = [
        "--" + k.replace("_", "-")
        for k, v in vars(args).items()
        if k not in (*PHASE2_OPTIONS, "data", "out", "phase2_from", "no_progress")
        and v != parser.get_default(k)
    ]
    if given:
        raise ValueError(
            f"--phase2-from takes the recipe from the checkpoint; {', '.join(given)} cannot change it"
        )
    if args.seed is not None and args.seed != trained.seed:
        raise ValueError(
            f"--phase2-from: the checkpoint was trained with --seed {trained.seed}, which "
            "chose its validation episodes; give that seed or none"
        )
    changes: dict = {"bf16": not args.no_bf16, "threads": args.threads}
    for key, value in (
        ("phase2_epochs", args.phase2_epochs),
        ("causal_loss", args.causal_loss),
        ("phase2_policy_weight", args.phase2_policy_weight),
        ("phase2_select", args.phase2_select),
        ("batch_windows", args.batch),
        ("play", args.play),
    ):
        if value is not None:
            changes[key] = value
    return replace(trained, **changes)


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
