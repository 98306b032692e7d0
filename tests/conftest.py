"""Shared fixtures: a real civil-sim driver process and Zenoh client sessions on loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from civil.runtime.protocol import JointState, Keys, ResetReply, ResetRequest
from civil.runtime.transport import Latest, ZenohSettings, free_endpoint, open_client_session

# Under pytest-xdist (README's test command runs one worker per core) each worker and the
# processes it starts use one thread: two workers each training on both cores would
# halve each other's speed and starve the real-time tests of the other. Set before any
# test module imports torch (civil.runtime does not).
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@dataclass
class DriverProcess:
    proc: subprocess.Popen
    settings: ZenohSettings
    keys: Keys

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 5.0) -> float:
        """Signal the driver and return how long it took to exit (s)."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout)
        return time.monotonic() - t0


def start_driver(*extra: str, robot: str = "testbot") -> DriverProcess:
    endpoint = free_endpoint()
    cmd = [
        sys.executable,
        "-m",
        "civil.sim_robot.cli",
        "--robot",
        robot,
        "--zenoh-endpoint",
        endpoint,
        *extra,
    ]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    settings = ZenohSettings(endpoint=endpoint, connect_timeout_s=20.0)
    driver = DriverProcess(proc, settings, Keys(robot))
    # Wait until the driver publishes states.
    session = open_client_session(settings)
    try:
        states = Latest(session, driver.keys.state, JointState.decode)
        if states.wait(timeout=20.0) is None:
            proc.kill()
            raise RuntimeError(
                f"driver published no state: {proc.communicate()[1].decode()[-2000:]}"
            )
        states.close()
    finally:
        session.close()
    return driver


@pytest.fixture(scope="module")
def driver() -> Iterator[DriverProcess]:
    d = start_driver()
    yield d
    d.stop()
    if d.proc.poll() is None:
        d.proc.kill()


@pytest.fixture
def session(driver: DriverProcess):
    s = open_client_session(driver.settings)
    yield s
    s.close()


def reset(session, keys: Keys, scene: str = "", seq: int = 1) -> ResetReply:
    replies = list(
        session.get(keys.reset, payload=ResetRequest(seq=seq, scene=scene).encode(), timeout=10.0)
    )
    assert len(replies) == 1, replies
    assert replies[0].ok is not None, replies[0].err
    return ResetReply.decode(replies[0].ok.payload.to_bytes())


def collected_once(tmp_path_factory, name: str, task: str, episodes: int, play: int) -> Path:
    """A small real dataset, collected with the real simulator, expert and language
    grounding once per test run: under pytest-xdist the first worker to ask collects it,
    under a lock, into the run's directory that all workers share, and the others read it
    (the tests only read it). Collecting it is a worker's longest setup."""
    from filelock import FileLock

    from civil.sim_robot.collect import CollectConfig, collect, packaged_grounder

    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared / f"{name}.hdf5"
    with FileLock(f"{out}.lock"):
        if not out.exists():
            part = tmp_path_factory.mktemp(f"{name}-collecting") / out.name
            collect(
                CollectConfig(task=task, out=part, episodes=episodes, play=play, progress=False),
                packaged_grounder(),
            )
            os.replace(part, out)  # whole or not at all for the workers that wait
    return out


@pytest.fixture(scope="session")
def tiny_pick_dataset(tmp_path_factory) -> Path:
    """6 pick demonstrations and 2 play episodes."""
    return collected_once(tmp_path_factory, "pick", "pick", episodes=6, play=2)


@pytest.fixture(scope="session")
def tiny_light_dataset(tmp_path_factory) -> Path:
    """4 light demonstrations and 1 play episode."""
    return collected_once(tmp_path_factory, "light", "light", episodes=4, play=1)
