"""Benchmark the simulated Franka driver over Zenoh on loopback.

For each configuration (cameras rendering, cameras off) it starts a real ``civil-sim``
process, streams joint-velocity commands at 250 Hz to it for ``--seconds`` while
recording the joint-state stream, then stops it with SIGINT and reads its statistics.
A bare 240 Hz sleep loop in this process is measured alongside as the machine's floor.

    python bench/bench_driver.py --seconds 20 [--json]

Reported: command latency publish -> driver receipt (p50/p99, ms), state-stream rate
(Hz) and inter-arrival p99 (ms) at the client, physics-tick lateness (p50/p99/max, ms),
ticks that overran, camera frames per second, and the real-time factor.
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


def run_driver(seconds: float, cameras: bool, command_hz: float = 250.0) -> dict[str, float]:
    endpoint = free_endpoint()
    keys = Keys("bench")
    cmd = [sys.executable, "-m", "civil.sim_robot.cli", "--robot", keys.robot]
    cmd += ["--zenoh-endpoint", endpoint, "--json"]
    if not cameras:
        cmd.append("--no-cameras")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    session = open_client_session(ZenohSettings(endpoint=endpoint, connect_timeout_s=30))
    arrivals: list[float] = []
    states = Latest(
        session,
        keys.state,
        JointState.decode,
        on_message=lambda _m: arrivals.append(time.perf_counter()),
    )
    if states.wait(30.0) is None:
        proc.kill()
        raise RuntimeError(f"driver published nothing: {proc.communicate()[1][-2000:]}")
    time.sleep(1.5)  # let the render process come up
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
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=10)
    session.close()
    lines = [line for line in out.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"driver failed ({proc.returncode}): {err[-2000:]}")
    stats = json.loads(lines[-1])
    gaps = np.diff(window) * 1e3
    return {
        "command_latency_ms_p50": stats["command_latency_ms_p50"],
        "command_latency_ms_p99": stats["command_latency_ms_p99"],
        "state_rate_hz": (len(window) - 1) / (window[-1] - window[0]),
        "state_gap_ms_p99": float(np.percentile(gaps, 99)),
        "tick_late_ms_p50": stats["tick_late_ms_p50"],
        "tick_late_ms_p99": stats["tick_late_ms_p99"],
        "tick_late_ms_max": stats["tick_late_ms_max"],
        "overrun_ticks_pct": 100.0 * stats["overruns"] / max(1, stats["ticks"]),
        "camera_fps": stats["frames_published"] / stats["wall_time_s"],
        "real_time_factor": stats["real_time_factor"],
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--json", action="store_true", help="also print one JSON line")
    args = p.parse_args()
    results = {
        "cameras on (200x200 + 84x84 @ 10 Hz)": run_driver(args.seconds, cameras=True),
        "cameras off": run_driver(args.seconds, cameras=False),
        "bare 240 Hz sleep loop": sleep_loop_floor(args.seconds),
    }
    metrics = list(next(iter(results.values())).keys())
    names = list(results)
    print(f"{'metric':<26}" + "".join(f"{n[:38]:>40}" for n in names))
    for m in metrics:
        row = "".join(f"{results[n][m]:>40.3f}" if m in results[n] else f"{'-':>40}" for n in names)
        print(f"{m:<26}{row}")
    if args.json:
        print(json.dumps({"seconds": args.seconds, "results": results}))


if __name__ == "__main__":
    main()
