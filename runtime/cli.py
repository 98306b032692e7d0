"""``civil-run``: run an exported policy on a robot, live in Rerun.

    civil-run --robot sim [--model DIR] [--task pick] [--episodes N] [--seed S]
              [--split train|test] [--scenarios FILE] [--rerun spawn|serve|save:PATH|off]
              [--rerun-bind ADDR] [--rerun-raw-images]
              [--zenoh-config FILE] [--json] [--attach] [--camera static=0 --camera ego=2]
    civil-run --robot franka --fci-ip HOST [--max-speed 0.25] [--realtime ignore]
              --camera static=0 --camera ego=2 ...

``--robot sim`` starts a civil-sim driver and stops it at the end; ``--fci-ip HOST``
starts civil-franka for the Franka at HOST the same way; ``--attach`` (or any other robot
name without ``--fci-ip``) uses a driver that is already running. Exit status: 0 when the run
finished, 1 after a safety stop (the arm was stopped first), 2 when it could not start.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from civil.runtime.app import SHIPPED_MODEL, FrankaSettings, RunError, RunSettings, Summary, run
from civil.runtime.cameras import CameraError, parse_camera
from civil.runtime.telemetry import TelemetryError, TelemetrySettings


def add_franka_arguments(p: argparse.ArgumentParser, fci_help: str) -> None:
    """--fci-ip, --max-speed and --realtime: civil-franka's, as civil-run and civil-record
    start it (runtime.app.FrankaSettings)."""
    p.add_argument("--fci-ip", metavar="HOST", help=fci_help)
    p.add_argument(
        "--max-speed",
        type=float,
        default=0.25,
        metavar="FRACTION",
        help="with --fci-ip: the robot's velocity limits scaled by this (default %(default)s)",
    )
    p.add_argument(
        "--realtime",
        choices=("enforce", "ignore"),
        default="enforce",
        help="with --fci-ip: 'ignore' on a kernel without real-time scheduling",
    )


def add_rerun_arguments(p: argparse.ArgumentParser) -> None:
    """--rerun, --rerun-bind, --rerun-raw-images (:func:`rerun_settings` reads them)."""
    p.add_argument("--rerun", default="off", help="spawn | serve | save:PATH | off")
    p.add_argument(
        "--rerun-bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="address --rerun serve listens on (default: this computer only; 0.0.0.0 "
        "exposes the robot's state and images, unauthenticated, to the network)",
    )
    p.add_argument(
        "--rerun-raw-images",
        action="store_true",
        help="log camera images raw (default: JPEG, some 15 times fewer bytes)",
    )


def rerun_settings(args: argparse.Namespace) -> TelemetrySettings:
    """The telemetry settings of :func:`add_rerun_arguments`' options; TelemetryError for a
    malformed --rerun."""
    return dataclasses.replace(
        TelemetrySettings.parse(args.rerun), bind=args.rerun_bind, raw_images=args.rerun_raw_images
    )


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        type=Path,
        default=SHIPPED_MODEL,
        help="exported model directory (default: the shipped pick model)",
    )
    p.add_argument(
        "--robot",
        default="sim",
        help="'sim' starts a simulated Franka; another name attaches to that robot",
    )
    p.add_argument("--attach", action="store_true", help="use a driver that is already running")
    p.add_argument(
        "--recover",
        action="store_true",
        help="a driver that reports FAULT when the run starts is asked to recover first (a "
        'reset {"recover": true}: libfranka\'s error recovery; docs/real-robot.md)',
    )
    add_franka_arguments(
        p, "start civil-franka for the Franka at HOST (its FCI address), named by --robot"
    )
    p.add_argument("--task", help="task of the scenarios (default: the model's)")
    p.add_argument("--seed", type=int, default=0, help="first scenario seed")
    p.add_argument("--split", choices=("train", "test"), default="test")
    p.add_argument("--scenarios", type=Path, help="a scenario file instead of --split/--seed")
    add_rerun_arguments(p)
    p.add_argument(
        "--zenoh-endpoint",
        help="where the driver listens (default: tcp/127.0.0.1:7447, or a free port for --robot sim)",
    )
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config file")
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=SOURCE",
        help="an OpenCV device or video file for a camera",
    )
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per model")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.add_argument("-v", "--verbose", action="store_true")


def settings_from(args: argparse.Namespace) -> RunSettings:
    return RunSettings(
        model=args.model,
        robot=args.robot,
        attach=args.attach,
        recover=args.recover,
        franka=None
        if args.fci_ip is None
        else FrankaSettings(args.fci_ip, args.max_speed, args.realtime),
        task=args.task,
        episodes=args.episodes,
        seed=args.seed,
        split=args.split,
        scenarios=args.scenarios,
        rerun=rerun_settings(args),
        zenoh_endpoint=args.zenoh_endpoint,
        zenoh_config=args.zenoh_config,
        cameras=tuple(parse_camera(c) for c in args.camera),
        threads=args.threads,
        retries=getattr(args, "retries", 0),  # civil-eval's option; civil-run never retries
        fail_episode_on=getattr(args, "fail_episode_on", ()),  # civil-eval's (evaluate.py)
    )


def run_command(
    prog: str,
    args: argparse.Namespace,
    on_episode: Callable[[Summary], None] | None = None,
    on_end: Callable[[], None] | None = None,
) -> tuple[int, Summary | None]:
    """Run with signal handling; returns the exit status and the summary (None if it
    could not start). ``on_end`` runs when the run has ended, before its last line is
    printed (civil-eval closes its progress bar there, so that the line comes last)."""
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    refused: Exception | None = None
    try:
        summary = run(settings_from(args), stop, on_episode)
    except (RunError, CameraError, TelemetryError, ValueError) as exc:
        refused = exc
    finally:
        # The arm is at rest and the driver stopped: from here a signal ends the process at
        # once, whatever the Rerun SDK still waits on at exit.
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if on_end is not None:
            on_end()
    if refused is not None:
        print(f"{prog}: {refused}", file=sys.stderr)
        return 2, None
    if summary.stopped_by is not None:
        print(f"{prog}: arm stopped ({summary.stopped_by}): {summary.stop_detail}", file=sys.stderr)
        return 1, summary
    return 0, summary


def exit_status(code: int, summary: Summary | None) -> int:
    """``code``, or the process ends here with it when the Rerun viewer never took the end
    of the recording: the SDK would wait on it for some ten seconds at exit, for data
    nobody will see."""
    if summary is not None and not summary.telemetry_delivered:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def print_summary(summary: Summary, as_json: bool) -> None:
    s = summary.as_json()
    if as_json:
        print(json.dumps(s), flush=True)
        return
    rate = "-" if s["success_rate"] is None else f"{s['success_rate']:.2f}"
    print(f"episodes {s['episodes']}, successes {s['successes']} (rate {rate}), steps {s['steps']}")
    if s["policy_tick_ms_p50"] is not None:
        print(
            f"policy tick p50 {s['policy_tick_ms_p50']:.2f} ms, p99 {s['policy_tick_ms_p99']:.2f} ms; "
            f"loop jitter p99 {s['loop_jitter_ms_p99']:.2f} ms; deadline misses {s['deadline_misses']}; "
            f"telemetry dropped {s['telemetry_dropped']}; "
            + ("completed" if s["stopped_by"] is None else f"stopped by {s['stopped_by']}")
        )
    if s.get("encode_static_ms_p50") is not None:
        print(
            f"encoders per frame p50 static {s['encode_static_ms_p50']:.2f} ms, ego "
            f"{s['encode_ego_ms_p50']:.2f} ms; frame to target p50 "
            f"{s['frame_to_target_ms_p50']:.1f} ms, p99 {s['frame_to_target_ms_p99']:.1f} ms"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="civil-run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_run_arguments(p)
    p.add_argument("--episodes", type=int, default=1)
    args = p.parse_args(argv)
    code, summary = run_command("civil-run", args)
    if summary is not None:
        print_summary(summary, args.json)
    return exit_status(code, summary)


if __name__ == "__main__":
    sys.exit(main())
