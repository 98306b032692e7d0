"""``civil-franka``: drive a Franka through libfranka (franky) over the civil protocol until
SIGINT or SIGTERM; on either the arm ramps to rest before the driver exits."""

from __future__ import annotations

import argparse
import sys

from civil.runtime.endpoint import add_driver_arguments, driver_logging, serve, zenoh_settings
from civil.runtime.transport import TransportError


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
    add_driver_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    driver_logging(args)
    # Imported here so that --help answers without franky.
    from civil.franka.driver import FrankaConfig, FrankaDriver, FrankaError  # noqa: PLC0415

    try:
        config = FrankaConfig(
            fci_ip=args.fci_ip,
            robot=args.robot,
            zenoh=zenoh_settings(args),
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
    return serve(driver, args)


if __name__ == "__main__":
    sys.exit(main())
