"""``civil-sim``: run the PyBullet Franka driver until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from civil.runtime.endpoint import add_driver_arguments, driver_logging, serve, zenoh_settings
from civil.runtime.transport import TransportError
from civil.sim_robot.scene import Scene, SceneError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="civil-sim", description=__doc__)
    p.add_argument(
        "--robot", default="franka", help="robot name in the key expressions (civil/<robot>/...)"
    )
    p.add_argument(
        "--gui", action="store_true", help="open PyBullet's window instead of DIRECT mode"
    )
    p.add_argument("--scene", type=Path, help="scene JSON to load at start (default: a few blocks)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="camera frame rate (Hz)")
    p.add_argument("--state-hz", type=float, default=120.0, help="joint state rate (Hz)")
    p.add_argument(
        "--no-cameras", action="store_true", help="do not render or publish camera frames"
    )
    add_driver_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    driver_logging(args)
    # Imported here so that --help answers without loading PyBullet.
    from civil.sim_robot.driver import DriverConfig, SimDriver  # noqa: PLC0415

    try:
        scene = Scene.from_json(args.scene.read_text()) if args.scene else None
        config = DriverConfig(
            robot=args.robot,
            zenoh=zenoh_settings(args),
            camera_hz=args.camera_hz,
            state_hz=args.state_hz,
            cameras=not args.no_cameras,
            gui=args.gui,
        )
        driver = SimDriver(config, scene)
    except (OSError, SceneError, TransportError, ValueError) as exc:
        print(f"civil-sim: {exc}", file=sys.stderr)
        return 2
    return serve(driver, args)


if __name__ == "__main__":
    sys.exit(main())
