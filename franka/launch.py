"""Start franky-sim (libfranka's network protocol, MuJoCo, an FR3) and a civil-franka process
driving it, as child processes: for the driver's tests and bench/bench_driver.py.

Neither imports franky nor franky-sim here: both run in their own processes, started with
this interpreter (``sys.executable``), so the ``[franka]`` extra must be installed in it.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from civil.runtime.protocol import JointState, Keys
from civil.runtime.transport import (
    Latest,
    TransportError,
    ZenohSettings,
    free_endpoint,
    open_client_session,
)

SIM_START_S = 90.0  # MuJoCo and the server start in about 10 s on an idle machine
DRIVER_STATE_S = 30.0  # how long civil-franka may take to publish its first joint state
_ANNOUNCE = re.compile(r"Connect to the server using '([^']+)'")


class LaunchError(RuntimeError):
    """franky-sim or civil-franka did not come up; the message ends with its output."""


@dataclass
class FrankySim:
    """A franky-sim server process; it picks a free loopback address (127.x.y.z) itself,
    so that servers started side by side never collide on ports 1337/1338."""

    proc: subprocess.Popen
    host: str
    output: list[str] = field(default_factory=list)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def start_franky_sim(timeout_s: float = SIM_START_S) -> FrankySim:
    """A franky-sim server backed by MuJoCo, once it announces its address."""
    proc = subprocess.Popen(
        [sys.executable, "-c", "from franky_sim.run_server import main; main()", "-s", "mujoco"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    output: list[str] = []

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            output.append(line)
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        if match := _ANNOUNCE.search(line):
            return FrankySim(proc, match.group(1), output)
    proc.kill()
    proc.wait(10)
    raise LaunchError(f"franky-sim did not start: {''.join(output)[-2000:]}")


@dataclass
class FrankaProcess:
    """A civil-franka process (started with ``--json``) and how to reach it."""

    proc: subprocess.Popen
    settings: ZenohSettings
    keys: Keys
    stderr: str = ""  # what it logged, once stopped

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> tuple[float, str]:
        """Signal the driver; how long it took to exit (s), and its stdout."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        out, self.stderr = self.proc.communicate(timeout=timeout)
        return time.monotonic() - t0, out

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(timeout=10)


def start_franka(sim: FrankySim, robot: str, *extra: str) -> FrankaProcess:
    """civil-franka driving ``sim`` on a free loopback endpoint (``--realtime ignore``,
    ``--json``, then ``extra``), once its first joint state arrives."""
    endpoint = free_endpoint()
    cmd = [sys.executable, "-m", "civil.franka.cli", "--fci-ip", sim.host, "--robot", robot]
    cmd += ["--realtime", "ignore", "--zenoh-endpoint", endpoint, "--json", *extra]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    settings = ZenohSettings(endpoint=endpoint, connect_timeout_s=20.0)
    driver = FrankaProcess(proc, settings, Keys(robot))
    try:
        session = open_client_session(settings)
    except TransportError:
        proc.kill()
        raise LaunchError(f"civil-franka did not start: {proc.communicate()[1][-2000:]}") from None
    try:
        states = Latest(session, driver.keys.state, JointState.decode)
        if states.wait(timeout=DRIVER_STATE_S) is None:
            proc.kill()
            raise LaunchError(f"civil-franka published no state: {proc.communicate()[1][-2000:]}")
        states.close()
    finally:
        session.close()
    return driver
