"""Benchmark the robot drivers over Zenoh on loopback: the simulated Franka (civil-sim) and
the libfranka driver (civil-franka) side by side.

For civil-sim it starts a real ``civil-sim`` process with its cameras rendering, then one
without cameras; for civil-franka a real franky-sim (libfranka's network protocol, MuJoCo,
an FR3) and a real ``civil-franka`` driving it, started as tests/franka starts them
(``civil.franka.launch``). To each it streams joint-velocity commands at 250 Hz for
``--seconds`` while recording the joint-state stream, then stops it (SIGINT, SIGTERM) and
reads its statistics. A bare 240 Hz sleep loop in this process is measured alongside as the
machine's floor.

    python bench/bench_driver.py --seconds 20 [--driver sim] [--driver franka] [--json]

Reported: command latency publish -> driver receipt (p50/p95/p99, ms; p95 where the driver
reports it), state-stream rate (Hz) and inter-arrival p95/p99 (ms) at the client,
control-tick lateness (p50/p99/max, ms), ticks that overran; for civil-sim also camera
frames per second and the real-time factor. franky-sim's own 1 kHz loop runs in Python on
the same machine, so civil-franka's numbers here include its load.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from civil.runtime.protocol import JointState, JointVelocityCommand, Keys
from civil.runtime.transport import Latest, ZenohSettings, free_endpoint, open_client_session


def sleep_loop_floor(seconds: float, hz: float = 240.0) -> dict[str, float]:
    """Lateness of a bare real-time sleep loop: what the OS and this machine allow."""
    dt = 1.0 / hz
    nxt = time.perf_counter()
    late = []
    end = nxt + seconds
    while nxt < end:
        nxt += dt
        d = nxt - time.perf_counter()
        late.append(max(0.0, -d))
        if d > 0:
            time.sleep(d)
    a = np.asarray(late) * 1e3
    return {
        "tick_late_ms_p50": float(np.percentile(a, 50)),
        "tick_late_ms_p99": float(np.percentile(a, 99)),
        "tick_late_ms_max": float(a.max()),
    }


def _measure(session: zenoh.Session, keys: Keys, seconds: float, command_hz: float) -> list[float]:
    """Stream joint-velocity commands at ``command_hz`` for ``seconds``; the arrival times
    (perf_counter, s) of the joint states received meanwhile."""
    arrivals: list[float] = []
    states = Latest(
        session,
        keys.state,
        JointState.decode,
        on_message=lambda _m: arrivals.append(time.perf_counter()),
    )
    if states.wait(30.0) is None:
        raise RuntimeError("the driver published no joint state")
    pub = session.declare_publisher(keys.command)
    stop = threading.Event()

    def commands() -> None:
        seq, period = 0, 1.0 / command_hz
        nxt = time.perf_counter()
        while not stop.is_set():
            seq += 1
            dq = np.zeros(7)
            dq[6] = 0.3 * np.sin(seq * period * 2.0)  # a gentle wrist motion
            pub.put(
                JointVelocityCommand(
                    seq=seq, time=time.time(), ttl=0.05, dq=dq, gripper=0.0
                ).encode()
            )
            nxt += period
            time.sleep(max(0.0, nxt - time.perf_counter()))

    sender = threading.Thread(target=commands, daemon=True)
    t0 = time.perf_counter()
    n0 = len(arrivals)
    sender.start()
    time.sleep(seconds)
    t1 = time.perf_counter()
    window = [t for t in arrivals[n0:] if t0 <= t <= t1]
    stop.set()
    sender.join()
    pub.undeclare()
    states.close()
    return window


def _metrics(stats: dict[str, float], window: list[float]) -> dict[str, float]:
    """What both drivers report: command latency (driver side), the state stream (client
    side), control-tick lateness and overruns."""
    gaps = np.diff(window) * 1e3
    out = {
        name: stats[name]
        for name in ("command_latency_ms_p50", "command_latency_ms_p95", "command_latency_ms_p99")
        if name in stats
    }
    out |= {
        "state_rate_hz": (len(window) - 1) / (window[-1] - window[0]),
        "state_gap_ms_p95": float(np.percentile(gaps, 95)),
        "state_gap_ms_p99": float(np.percentile(gaps, 99)),
        "tick_late_ms_p50": stats["tick_late_ms_p50"],
        "tick_late_ms_p99": stats["tick_late_ms_p99"],
        "tick_late_ms_max": stats["tick_late_ms_max"],
        "overrun_ticks_pct": 100.0 * stats["overruns"] / max(1, stats["ticks"]),
    }
    return out


def _json_line(out: str, err: str, returncode: int | None) -> dict[str, float]:
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if returncode != 0 or not lines:
        raise RuntimeError(f"driver failed ({returncode}): {err[-2000:]}")
    return json.loads(lines[-1])


def run_sim(seconds: float, cameras: bool, command_hz: float = 250.0) -> dict[str, float]:
    """A ``civil-sim`` process (PyBullet), cameras rendering or not."""
    endpoint = free_endpoint()
    keys = Keys("bench")
    cmd = [sys.executable, "-m", "civil.sim_robot.cli", "--robot", keys.robot]
    cmd += ["--zenoh-endpoint", endpoint, "--json"]
    if not cameras:
        cmd.append("--no-cameras")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        session = open_client_session(ZenohSettings(endpoint=endpoint, connect_timeout_s=30))
        try:
            time.sleep(1.5)  # let the render process come up
            window = _measure(session, keys, seconds, command_hz)
        finally:
            session.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    stats = _json_line(out, err, proc.returncode)
    return _metrics(stats, window) | {
        "camera_fps": stats["frames_published"] / stats["wall_time_s"],
        "real_time_factor": stats["real_time_factor"],
    }


def run_franka(seconds: float, command_hz: float = 250.0) -> dict[str, float]:
    """A ``civil-franka`` process driving a franky-sim (MuJoCo, an FR3) through libfranka,
    both started as the driver's tests start them (civil.franka.launch)."""
    from civil.franka.launch import start_franka, start_franky_sim  # noqa: PLC0415

    sim = start_franky_sim()
    try:
        driver = start_franka(sim, "benchfr")
        try:
            session = open_client_session(driver.settings)
            try:
                window = _measure(session, driver.keys, seconds, command_hz)
            finally:
                session.close()
            _, out = driver.stop()
        finally:
            driver.kill()
    finally:
        sim.kill()
    return _metrics(_json_line(out, driver.stderr, driver.proc.returncode), window)


METRICS = (  # the table's rows, in this order
    "command_latency_ms_p50",
    "command_latency_ms_p95",
    "command_latency_ms_p99",
    "state_rate_hz",
    "state_gap_ms_p95",
    "state_gap_ms_p99",
    "tick_late_ms_p50",
    "tick_late_ms_p99",
    "tick_late_ms_max",
    "overrun_ticks_pct",
    "camera_fps",
    "real_time_factor",
)
SIM_ON = "civil-sim, cameras on (200x200+84x84)"
SIM_OFF = "civil-sim, cameras off"
FRANKA = "civil-franka + franky-sim (FR3)"
FLOOR = "bare 240 Hz sleep loop"


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0, help="per configuration")
    p.add_argument(
        "--driver",
        action="append",
        choices=("sim", "franka"),
        help="which drivers to measure, side by side in one run (default: both)",
    )
    p.add_argument("--json", action="store_true", help="also print one JSON line")
    args = p.parse_args()
    if not args.seconds > 0:
        p.error(f"--seconds must be positive, got {args.seconds}")
    drivers = args.driver or ["sim", "franka"]
    results: dict[str, dict[str, float]] = {}
    try:
        if "sim" in drivers:
            results[SIM_ON] = run_sim(args.seconds, cameras=True)
            results[SIM_OFF] = run_sim(args.seconds, cameras=False)
        if "franka" in drivers:
            results[FRANKA] = run_franka(args.seconds)
    except RuntimeError as exc:  # a driver that did not start or did not report
        print(f"bench_driver: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    results[FLOOR] = sleep_loop_floor(args.seconds)
    first = {m: i for i, m in enumerate(METRICS)}
    metrics = sorted({m for r in results.values() for m in r}, key=lambda m: first[m])
    names = list(results)
    print(f"{'metric':<26}" + "".join(f"{n[:38]:>40}" for n in names))
    for m in metrics:
        row = "".join(f"{results[n][m]:>40.3f}" if m in results[n] else f"{'-':>40}" for n in names)
        print(f"{m:<26}{row}")
    if args.json:
        print(json.dumps({"seconds": args.seconds, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
