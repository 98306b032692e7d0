"""``civil-record``: record a person's demonstrations into a civil dataset.

    civil-record (--robot sim | --robot NAME --fci-ip HOST [--max-speed F] [--realtime M]
                  | --attach NAME) --task TASK --out FILE.hdf5 [--append]
                 [--markers sim|aruco --calibration FILE] [--camera static=SRC --camera ego=SRC]
                 [--prompt TEXT|ask] --teleop keyboard|gamepad[:N]|script:FILE|none
                 [--rerun spawn|serve|save:PATH|off]

``--robot sim`` starts a simulated Franka (civil-sim with its ground truth,
``civil.record.sim_truth``) and stops it at the end; ``--robot NAME --fci-ip HOST``
starts civil-franka for the Franka at HOST as civil-run does (``civil.runtime.app
.DriverProcess``); ``--attach NAME`` records from the driver of robot NAME already
running. ``--teleop keyboard`` drives the grasp point from the terminal's keys,
``gamepad[:N]`` from a game controller (``civil.record.gamepad``: the sticks, triggers
and buttons of any pad SDL has a mapping for), ``script:FILE`` from a scripted input file (JSON lines, see
``civil.record.teleop.ScriptTeleop``), ``none`` records kinesthetic teaching: nothing is
commanded, the person moves the arm, and the keys only start and end episodes.

Markers: ``sim`` (the default) reads the simulator's ground truth; ``aruco`` (the default
with ``--calibration`` or ``--fci-ip``) reads the ArUco marker cubes the cameras see, with
the cameras and cubes of ``--calibration FILE`` (``civil.record.calibration``), and
stores the images with the markers inpainted. ``--camera NAME=SOURCE`` (an OpenCV device index or a
video file) stands in for a camera the driver does not publish (civil-franka publishes
none). ``--prompt ask`` asks for the prompt before each episode, on the terminal (the
keyboard teleop gives the terminal back while the line is typed) or from stdin.

``--rerun`` shows the session live in Rerun as civil-run's telemetry does: both cameras,
the arm and (in the simulator) the scene's objects in 3D, the teleop's joint velocity
target beside the controller's smoothed command, the gripper, and every line the recorder
prints as an event.

Keys: Enter starts an episode (the robot resets to the task's next scenario), s saves
it, d discards it, r records the same scenario again, q quits. The file is the format of
``civil-collect`` (same checker, ``--append`` and writer lock); every saved episode is
on disk at once, whatever stops the recorder afterwards.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from civil.dataset.format import DatasetError, DatasetLock
from civil.record.calibration import CalibrationError, load_calibration
from civil.record.grounding import GroundingError, GroundingProcess
from civil.record.recorder import RecordConfig, Recorder, RecordError
from civil.record.teleop import (
    HELP,
    KeyboardTeleop,
    ScriptTeleop,
    Teleop,
    TeleopError,
    read_stdin_line,
)
from civil.runtime.app import DriverProcess, FrankaSettings
from civil.runtime.cameras import CameraError, parse_camera
from civil.runtime.cli import add_franka_arguments, add_rerun_arguments, rerun_settings
from civil.runtime.transport import (
    DEFAULT_ENDPOINT,
    TransportError,
    ZenohSettings,
    free_endpoint,
)

TASKS = ("pick", "light", "stack")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="civil-record", description="Record human demonstrations.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--robot",
        metavar="sim|NAME",
        help="sim: start a simulated Franka; NAME with --fci-ip: start civil-franka",
    )
    where.add_argument("--attach", metavar="NAME", help="record from robot NAME's running driver")
    add_franka_arguments(p, "with --robot NAME: the Franka's FCI address")
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    p.add_argument("--append", action="store_true", help="continue an existing file")
    p.add_argument(
        "--markers",
        choices=("sim", "aruco"),
        help="sim: the simulator's ground truth (the default); aruco: ArUco marker cubes "
        "seen by the cameras (the default with --calibration or --fci-ip)",
    )
    p.add_argument(
        "--calibration",
        type=Path,
        metavar="FILE",
        help="with --markers aruco: the cameras' intrinsics and poses and the marker cubes (JSON)",
    )
    p.add_argument(
        "--camera",
        action="append",
        default=[],
        metavar="NAME=SOURCE",
        help="static or ego from an OpenCV device index or video file, for a driver that "
        "publishes no such camera",
    )
    p.add_argument(
        "--prompt",
        metavar="TEXT|ask",
        help="what the person says; ask: asked before each episode (default: the "
        "simulator's scenario prompts)",
    )
    p.add_argument(
        "--teleop",
        required=True,
        metavar="keyboard|gamepad[:N]|script:FILE|none",
        help="the teleop device (gamepad: the first game controller SDL finds, or the N-th); "
        "none: kinesthetic teaching",
    )
    p.add_argument("--split", default="train", choices=["train", "test"])
    p.add_argument("--seed", type=int, default=0, help="first scenario seed")
    p.add_argument("--max-seconds", type=float, default=60.0, help="longest episode (s)")
    add_rerun_arguments(p)
    p.add_argument(
        "--zenoh-endpoint", help=f"where the driver listens (default {DEFAULT_ENDPOINT})"
    )
    p.add_argument("--zenoh-config", type=Path, help="a Zenoh JSON5 config file instead")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def open_device(spec: str) -> tuple[Teleop, str]:
    """The device of ``--teleop`` and its name for the episodes' attributes."""
    if spec in ("keyboard", "none"):
        return KeyboardTeleop(), "keyboard"
    if spec.startswith("script:"):
        return ScriptTeleop.from_file(Path(spec.removeprefix("script:"))), "script"
    if spec == "gamepad" or spec.startswith("gamepad:"):
        index = spec.removeprefix("gamepad").removeprefix(":") or "0"
        if not index.isdigit():
            raise TeleopError(
                f"--teleop gamepad:N takes the pad's number (0, 1, ...), got {spec!r}"
            )
        from civil.record.gamepad import GamepadTeleop  # noqa: PLC0415

        return GamepadTeleop(int(index)), "gamepad"
    raise TeleopError(f"--teleop must be keyboard, gamepad[:N], script:FILE or none, got {spec!r}")


def settings_from(args: argparse.Namespace) -> tuple[RecordConfig, FrankaSettings | None]:
    """The session's config from the command line, every input checked before anything
    starts; ValueError (or CalibrationError, CameraError) with one line."""
    sim = args.robot == "sim"
    franka = None
    if args.robot is not None and not sim:
        if args.fci_ip is None:
            raise ValueError(
                f"--robot {args.robot} starts civil-franka: give --fci-ip HOST (or --attach "
                f"{args.robot} for a driver already running)"
            )
        franka = FrankaSettings(args.fci_ip, args.max_speed, args.realtime)
    elif args.fci_ip is not None:
        raise ValueError("--fci-ip starts civil-franka: name the robot with --robot NAME (not sim)")
    markers = args.markers or ("aruco" if args.calibration or franka else "sim")
    if markers == "aruco" and args.calibration is None:
        raise ValueError(
            "--markers aruco needs --calibration FILE (the cameras and the marker cubes); "
            "a simulator's ground truth is --robot sim or --markers sim"
        )
    if markers == "sim" and args.calibration is not None:
        raise ValueError("--calibration is for --markers aruco")
    if markers == "sim" and franka is not None:
        raise ValueError("civil-franka has no simulator ground truth: use --markers aruco")
    calibration = load_calibration(args.calibration) if markers == "aruco" else None
    cameras = tuple(parse_camera(c) for c in args.camera)
    if franka is not None:
        missing = [c for c in ("static", "ego") if c not in dict(cameras)]
        if missing:
            raise ValueError(
                f"civil-franka publishes no camera frames: give --camera {missing[0]}=DEVICE|FILE"
            )
    robot = "franka" if sim else (args.attach or args.robot)
    endpoint = args.zenoh_endpoint or (free_endpoint() if args.attach is None else DEFAULT_ENDPOINT)
    ask = args.prompt == "ask"
    config = RecordConfig(
        task=args.task,
        out=args.out,
        robot=robot,
        zenoh=ZenohSettings(endpoint, args.zenoh_config, connect_timeout_s=20.0),
        append=args.append,
        prompt=None if ask else args.prompt,
        kinesthetic=args.teleop == "none",
        teleop_name=args.teleop.split(":")[0],
        split=args.split,
        seed=args.seed,
        max_seconds=args.max_seconds,
        calibration=calibration,
        cameras=cameras,
        ask_prompt=ask,
        rerun=rerun_settings(args),
    )
    return config, franka


def start_sim(robot: str, endpoint: str, zenoh_config: Path | None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "civil.record.sim_truth", "--robot", robot]
    cmd += ["--zenoh-endpoint", endpoint]
    if zenoh_config is not None:
        cmd += ["--zenoh-config", str(zenoh_config)]
    # Its own session: a Ctrl-C in the terminal reaches the recorder, which stops the arm
    # and then the simulator.
    return subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, start_new_session=True
    )


def stop_sim(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def say(line: str) -> None:
    print(line, flush=True)


def asker(config: RecordConfig, device: Teleop) -> Callable[[str], str] | None:
    """How ``--prompt ask`` reads the prompt: from the keyboard teleop's terminal (given
    back to line editing while the line is typed), else from stdin."""
    if not config.ask_prompt:
        return None
    if isinstance(device, KeyboardTeleop):
        return functools.partial(device.read_line, say=say)
    return functools.partial(read_stdin_line, say=say)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    sim = args.robot == "sim"
    driver: subprocess.Popen | None = None
    franka: DriverProcess | None = None
    ground = device = recorder = None
    try:
        config, franka_settings = settings_from(args)
        endpoint = config.zenoh.endpoint
        with DatasetLock(config.out) as lock:  # a second writer is refused before anything
            device, _ = open_device(args.teleop)
            ground = GroundingProcess()  # its model loads while the robot starts
            if sim:
                driver = start_sim(config.robot, endpoint, args.zenoh_config)
            elif franka_settings is not None:
                franka = DriverProcess(config.robot, endpoint, args.zenoh_config, franka_settings)
            try:
                recorder = Recorder(config, device, ground, lock, say, asker(config, device))
            except RecordError as exc:
                tail = franka.error_tail() if franka is not None else ""
                raise RecordError(f"{exc}: {tail}" if tail else str(exc)) from None
            if isinstance(device, KeyboardTeleop):
                say(HELP)
            try:
                report = recorder.run()
            finally:
                recorder.close()
    except KeyboardInterrupt:
        print(f"civil-record: interrupted; {args.out} holds every saved episode", file=sys.stderr)
        return 130
    except (
        CalibrationError,
        CameraError,
        DatasetError,
        GroundingError,
        RecordError,
        TeleopError,
        TransportError,
        ValueError,
        OSError,
    ) as exc:
        print(f"civil-record: {exc}", file=sys.stderr)
        return 2
    finally:
        for closer in (device, ground):
            if closer is not None:
                closer.close()
        if driver is not None:
            stop_sim(driver)
        if franka is not None:
            franka.stop()
    say(
        f"{args.out}: {len(report.saved)} episodes saved ({report.steps} steps), "
        f"{report.discarded} discarded"
    )
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
