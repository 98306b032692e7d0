"""A real franky-sim (libfranka's network protocol, MuJoCo, an FR3) and a real civil-franka
process driving it, started by :mod:`civil.franka.launch`, for the driver's tests. Skipped
only where franky-sim or franky cannot be imported (install the ``[franka]`` extra)."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator

import pytest

pytest.importorskip("franky", reason="franky-control is not installed (pip install -e '.[franka]')")
pytest.importorskip("franky_sim", reason="franky-sim is not installed (pip install -e '.[franka]')")

from civil.franka.launch import FrankaProcess, FrankySim, start_franka, start_franky_sim
from civil.runtime.transport import open_client_session


@pytest.fixture(scope="module")
def franky_sim() -> Iterator[FrankySim]:
    sim = start_franky_sim()
    yield sim
    sim.kill()


@pytest.fixture(scope="module")
def franka(franky_sim: FrankySim) -> Iterator[FrankaProcess]:
    d = start_franka(franky_sim, "frtest")
    yield d
    with contextlib.suppress(subprocess.TimeoutExpired):
        d.stop()
    if d.proc.poll() is None:
        d.proc.kill()


@pytest.fixture
def session(franka: FrankaProcess):
    s = open_client_session(franka.settings)
    yield s
    s.close()
