"""``civil-sim``: run the PyBullet Franka driver until SIGINT or SIGTERM."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from pathlib import Path

from civil.runtime.transport import DEFAULT_ENDPOINT, TransportError, ZenohSettings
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
    # Imported here so that --help answers without loading PyBullet.
    from civil.sim_robot.driver import DriverConfig, SimDriver  # noqa: PLC0415

    try:
        scene = Scene.from_json(args.scene.read_text()) if args.scene else None
        config = DriverConfig(
            robot=args.robot,
            zenoh=ZenohSettings(endpoint=args.zenoh_endpoint, config_file=args.zenoh_config),
            camera_hz=args.camera_hz,
            state_hz=args.state_hz,
            cameras=not args.no_cameras,
            gui=args.gui,
        )
        driver = SimDriver(config, scene)
    except (OSError, SceneError, TransportError, ValueError) as exc:
        print(f"civil-sim: {exc}", file=sys.stderr)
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
