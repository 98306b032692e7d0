"""What civil-run does with what a driver says and with how its own streams behave, against
a small conforming driver (``minidriver.py``) or civil-sim over Zenoh on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from civil.runtime.app import scenario_of
from civil.runtime.protocol import DriverMode, ResetReply, ResetRequest
from tests.runtime.minidriver import MiniDriver

pytestmark = pytest.mark.realtime


def civil_run_attached(d: MiniDriver, *args: str, timeout: float = 120) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "civil.runtime.cli",
            "--attach",
            "--robot",
            d.keys.robot,
            "--zenoh-endpoint",
            d.settings.endpoint,
            "--json",
            *args,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def last_json(out: str) -> dict:
    return json.loads([line for line in out.splitlines() if line.startswith("{")][-1])


def when_commanding(d: MiniDriver, n: int, then, timeout: float = 60.0) -> threading.Thread:
    """Run ``then()`` once the driver has received ``n`` commands of this episode."""

    def wait() -> None:
        deadline = time.monotonic() + timeout
        while len(d.received) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        then()

    t = threading.Thread(target=wait, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize(
    ("mode", "reason"),
    [(DriverMode.FAULT, "driver_fault"), (DriverMode.STOPPED, "driver_stopped")],
)
def test_a_driver_fault_or_unasked_stop_ends_the_run(mode: DriverMode, reason: str) -> None:
    d = MiniDriver(f"fault{int(mode)}")
    try:
        proc = civil_run_attached(d, "--episodes", "3")
        marks: dict[str, float] = {}

        def report() -> None:
            d.set_mode(mode, "joint 4: motor temperature")
            marks["reported"] = time.monotonic()

        when_commanding(d, 100, report)
        out, err = proc.communicate(timeout=120)
        exited = time.monotonic()
        assert proc.returncode == 1, err[-2000:]
        s = last_json(out)
        assert s["stopped_by"] == reason and s["episodes"] == 0, s
        assert f"arm stopped ({reason})" in err and "motor temperature" in err
        assert "Traceback" not in err
        # It stopped at once (three episodes would have taken a minute), the arm at rest.
        assert exited - marks["reported"] < 5.0
        time.sleep(0.3)  # the last commands still on their way
        cmds = d.commands()
        assert cmds and abs(cmds[-1].command.dq).max() < 1e-4
    finally:
        d.close()


@pytest.mark.parametrize(
    ("message", "said"),
    [
        ("{not json", "not valid JSON"),
        ('{"seed": 1.5}', "'seed' must be int"),
        ('{"in_gripper": true}', "'in_gripper' must be str"),
        ('{"a": ' + "[" * 40 + "]" * 40 + "}", "nests"),
    ],
)
def test_a_malformed_reset_reply_is_one_line(message: str, said: str) -> None:
    """A reply whose message starts with "{" is a scenario, strictly; otherwise one line."""

    def reply(request: ResetRequest, episode: int) -> ResetReply:
        return ResetReply(seq=request.seq, ok=True, episode=episode, message=message)

    d = MiniDriver("badreply", reply=reply)
    try:
        proc = civil_run_attached(d, "--episodes", "1")
        _out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err[-2000:]
        assert err.count("\n") == 1 and "malformed reset reply" in err and said in err, err
    finally:
        d.close()


def test_a_plain_confirmation_is_no_scenario() -> None:
    reply = ResetReply(seq=1, ok=True, episode=1, message="home, scene ignored")
    assert scenario_of(reply) == {}
    doc = {"task": "pick", "seed": 3, "seen": False, "in_gripper": None, "target": "red block"}
    assert scenario_of(ResetReply(seq=1, ok=True, episode=1, message=json.dumps(doc))) == doc


def test_an_unknown_task_is_one_line() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "civil.runtime.cli", "--robot", "sim", "--task", "foo"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert "Traceback" not in r.stderr and "refused" in last and "'foo'" in last, r.stderr
