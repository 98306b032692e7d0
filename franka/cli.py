"""``civil-franka``: drive a Franka through libfranka (franky) over the civil protocol until
SIGINT or SIGTERM; on either the arm ramps to rest before the driver exits."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from civil.runtime.transport import DEFAULT_ENDPOINT, TransportError, ZenohSettings


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="civil-franka", description=__doc__)
    p.add_argument(
        "--fci-ip", required=True, help="the robot's FCI address (franky-sim: 127.0.0.1)"
    )
    p.add_argument(
        "--robot", default="franka", help="robot name in the key expressions (civil/<robot>/...)"
    )
    p.add_argument(
        "--max-speed",
        type=float,
        default=0.25,
        help="fraction of the robot's velocity limits commands are clamped to (default %(default)s)",
    )
    p.add_argument(
        "--reset-dynamics",
        type=float,
        default=0.15,
        help="relative dynamics factor of the motions a reset makes; a reset's time bound "
        "follows from its distance at this factor (default %(default)s)",
    )
    p.add_argument(
        "--realtime",
        choices=("enforce", "ignore"),
        default="enforce",
        help="'ignore' runs on a kernel without real-time scheduling (default %(default)s)",
    )
    p.add_argument("--model", choices=("fr3", "panda"), help="default: from the robot's URDF")
    p.add_argument("--control-hz", type=float, default=200.0, help="state and target rate (Hz)")
    p.add_argument("--no-gripper", action="store_true", help="drive the arm only")
    p.add_argument(
        "--zenoh-endpoint", default=DEFAULT_ENDPOINT, help="where to listen (default %(default)s)"
    )
    p.add_argument(
        "--zenoh-config", type=Path, help="a Zenoh JSON5 config file, used instead of the defaults"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds of wall time")
    p.add_argument(
        "--json", action="store_true", help="print run statistics as one JSON line at exit"
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    # Imported here so that --help answers without franky.
    from civil.franka.driver import FrankaConfig, FrankaDriver, FrankaError  # noqa: PLC0415

    try:
        config = FrankaConfig(
            fci_ip=args.fci_ip,
            robot=args.robot,
            zenoh=ZenohSettings(endpoint=args.zenoh_endpoint, config_file=args.zenoh_config),
            control_hz=args.control_hz,
            max_speed=args.max_speed,
            reset_dynamics=args.reset_dynamics,
            realtime=args.realtime == "enforce",
            gripper=not args.no_gripper,
        )
        driver = FrankaDriver(config, model=args.model)
    except (FrankaError, TransportError, ValueError) as exc:
        print(f"civil-franka: {exc}", file=sys.stderr)
        return 2

    def _stop(signum: int, _frame: object) -> None:
        driver.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        stats = driver.run(args.duration)
    finally:
        driver.close()
    if args.json:
        print(json.dumps(stats.summary()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
