"""What civil-run does with what a driver says and with how its own streams behave, against
a small conforming driver (``minidriver.py``) or civil-sim over Zenoh on loopback."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from civil.runtime.app import SHIPPED_MODEL, scenario_of
from civil.runtime.controller import ArmController
from civil.runtime.limits import FRANKA
from civil.runtime.model_dir import META_FILE, ModelDirError, verify
from civil.runtime.protocol import DriverMode, JointState, ResetReply, ResetRequest
from civil.runtime.telemetry import Telemetry, TelemetrySettings
from civil.runtime.transport import Latest, free_endpoint, open_client_session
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


class _FaultingDriver:
    """A MiniDriver in FAULT that, as civil-franka does, refuses every reset but
    ``{"recover": true}``, which leaves FAULT; it records the reset documents."""

    REFUSAL = 'driver in FAULT (cartesian reflex); a reset with {"recover": true} recovers'

    def __init__(self, robot: str, faulted: bool = True, scenarios: bool = True) -> None:
        self.requests: list[str] = []
        self.scenarios = scenarios
        self.d = MiniDriver(robot, reply=self._reply)
        if faulted:
            self.d.set_mode(DriverMode.FAULT, "cartesian reflex")

    def _reply(self, request: ResetRequest, episode: int) -> ResetReply:
        self.requests.append(request.scene)
        if self.d.mode is DriverMode.FAULT:
            if json.loads(request.scene or "{}").get("recover") is True:
                self.d.set_mode(DriverMode.IDLE)
                return ResetReply(seq=request.seq, ok=True, episode=episode, message="recovered")
            return ResetReply(seq=request.seq, ok=False, episode=episode, message=self.REFUSAL)
        if not self.scenarios:
            return ResetReply(seq=request.seq, ok=False, episode=episode, message="no scenes")
        return ResetReply(seq=request.seq, ok=True, episode=episode, message="loaded")


def test_recover_asks_a_driver_in_fault_to_recover_and_then_runs() -> None:
    f = _FaultingDriver("recover")
    try:
        proc = civil_run_attached(f.d, "--episodes", "1", "--recover", "-v")
        stop = when_commanding(f.d, 50, lambda: proc.send_signal(signal.SIGINT))
        out, err = proc.communicate(timeout=120)
        stop.join()
        assert proc.returncode == 1, err[-2000:]  # ended by the signal, once commanding
        assert f.requests[0] == '{"recover": true}' and '"sample"' in f.requests[1]
        s = last_json(out)
        assert s["recovered_from"] == "cartesian reflex" and s["stopped_by"] == "signal", s
        assert "FAULT (cartesian reflex): asking it to recover" in err
    finally:
        f.d.close()


@pytest.mark.parametrize("recover", [False, True])
def test_a_refused_first_reset_is_one_line_and_recover_asks_only_a_driver_in_fault(
    recover: bool,
) -> None:
    """Without --recover a driver in FAULT refuses the scenario: one line that names the
    option. With it, a driver in no fault gets no recovery request."""
    f = _FaultingDriver(f"norecover{int(recover)}", faulted=not recover, scenarios=False)
    try:
        proc = civil_run_attached(f.d, "--episodes", "1", *(["--recover"] if recover else []))
        _out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err[-2000:]
        assert err.count("\n") == 1, err
        if recover:
            assert "the driver refused the scenario: no scenes" in err
        else:
            assert f.REFUSAL in err and "civil-run --recover asks it to" in err
        assert len(f.requests) == 1 and '"sample"' in f.requests[0]
    finally:
        f.d.close()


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


def _model_with(tmp_path: Path, name: str, edit) -> Path:
    """The shipped model with its metadata JSON edited (the ONNX files unchanged)."""
    out = tmp_path / name
    shutil.copytree(SHIPPED_MODEL, out)
    doc = json.loads((out / META_FILE).read_text())
    edit(doc)
    (out / META_FILE).write_text(json.dumps(doc))
    return out


@pytest.mark.parametrize("rate", [0.01, 1.0, 1000.0, float("inf"), "10"])
def test_a_policy_rate_outside_the_documented_range_is_refused(tmp_path: Path, rate) -> None:
    model = _model_with(tmp_path, "m", lambda d: d["common"].__setitem__("policy_rate_hz", rate))
    with pytest.raises(ModelDirError, match="policy_rate_hz must be a number from 2 to 50 Hz"):
        verify(model)


def test_civil_run_refuses_a_slow_model_in_one_line(tmp_path: Path) -> None:
    model = _model_with(tmp_path, "m", lambda d: d["common"].__setitem__("policy_rate_hz", 0.01))
    r = subprocess.run(
        [sys.executable, "-m", "civil.runtime.cli", "--robot", "sim", "--model", str(model)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "policy_rate_hz" in r.stderr


@contextmanager
def _controller(name: str) -> Iterator[tuple[MiniDriver, ArmController]]:
    """A MiniDriver and a started ArmController on it, all closed afterwards."""
    d = MiniDriver(name)
    session = None
    controller = None
    try:
        session = open_client_session(d.settings)
        states = Latest(session, d.keys.state, JointState.decode)
        assert states.wait(10.0) is not None
        controller = ArmController(session, d.keys, states, record=True)
        controller.start()
        yield d, controller
    finally:
        if controller is not None:
            controller.close()
        if session is not None:
            session.close()
        d.close()


def _assert_ramped_to_rest(controller: ArmController) -> None:
    v = np.array([v for _, v in controller.log])
    acc = np.diff(v, axis=0) * controller.config.rate_hz
    assert np.all(np.abs(acc) <= FRANKA.ddq_max * (1 + 1e-6) + 1e-6), np.abs(acc).max(axis=0)
    assert np.allclose(v[-1], 0.0, atol=1e-4)


def test_the_controller_stops_the_arm_when_no_fresh_action_comes() -> None:
    """A policy tick that hangs (a 0.01 Hz model's was 28 s): the controller thread stops
    the arm after the action timeout by itself, and says why."""
    with _controller("stale-action") as (_, controller):
        controller.begin_episode(action_timeout_s=0.3, ends_at=time.monotonic() + 60.0)
        dq = np.zeros(7)
        dq[0] = 0.5
        controller.set_target(dq, 0.0)
        time.sleep(0.15)
        assert controller.fault is None and controller.velocity[0] > 0.4
        time.sleep(0.6)
        assert controller.fault is not None and controller.fault.reason == "stale_action"
        _assert_ramped_to_rest(controller)
        controller.set_target(dq, 0.0)  # a late action does not restart the arm
        time.sleep(0.1)
        assert np.allclose(controller.velocity, 0.0, atol=1e-4)


def test_the_controller_stops_the_arm_when_the_episode_time_is_up() -> None:
    with _controller("time-up") as (_, controller):
        controller.begin_episode(action_timeout_s=5.0, ends_at=time.monotonic() + 0.4)
        dq = np.zeros(7)
        dq[1] = 0.5
        end = time.monotonic() + 1.2
        while time.monotonic() < end:  # a policy that keeps acting past the episode's end
            controller.set_target(dq, 0.0)
            time.sleep(0.05)
        assert controller.fault is None
        _assert_ramped_to_rest(controller)


def test_a_command_gap_longer_than_the_ttl_ends_the_run() -> None:
    """The runtime frozen for 0.2 s (stale limits are 0.5 s and the action timeout 0.3 s,
    so only the gap tells): a safety stop, counted in the summary."""
    d = MiniDriver("gap")
    try:
        proc = civil_run_attached(d, "--episodes", "3")

        def freeze() -> None:
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(0.2)
            os.kill(proc.pid, signal.SIGCONT)

        when_commanding(d, 250, freeze)
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 1, err[-2000:]
        s = last_json(out)
        assert s["stopped_by"] == "command_gap", s
        assert s["command_gaps"] >= 1 and s["command_gap_ms_max"] >= 150.0, s
        assert s["commands_sent"] > 250
    finally:
        d.close()


def test_a_joint_past_its_limit_brakes_within_the_limits_and_stops_the_episode() -> None:
    """Joint 1 moving at 1 rad/s is reported past its upper limit (pushed by contact, or a
    sensor): the commands decelerate under the acceleration limit instead of cutting to
    zero in one cycle, and the controller says why it stopped."""
    with _controller("pastlimit") as (d, controller):
        controller.begin_episode(action_timeout_s=5.0, ends_at=time.monotonic() + 60.0)
        dq = np.zeros(7)
        dq[0] = 1.0
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            controller.set_target(dq, 0.0)
            time.sleep(0.02)
        assert controller.velocity[0] == pytest.approx(1.0, abs=1e-3)
        d.push_joint(0, FRANKA.q_max[0] + 0.01)
        end = time.monotonic() + 0.5
        while time.monotonic() < end:  # the policy keeps asking
            controller.set_target(dq, 0.0)
            time.sleep(0.02)
        assert controller.fault is not None and controller.fault.reason == "joint_limit"
        assert "joint 1" in controller.fault.detail and "upper limit" in controller.fault.detail
        _assert_ramped_to_rest(controller)


def test_civil_run_stops_with_joint_limit_when_a_joint_is_past_it() -> None:
    d = MiniDriver("pastlimit-run")
    try:
        proc = civil_run_attached(d, "--episodes", "3")
        when_commanding(d, 100, lambda: d.push_joint(3, FRANKA.q_max[3] + 0.02))
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 1, err[-2000:]
        assert last_json(out)["stopped_by"] == "joint_limit"
        assert "joint 4" in err and "past its upper limit" in err
    finally:
        d.close()


def test_civil_eval_fails_the_episode_a_joint_limit_ends_and_goes_on(tmp_path: Path) -> None:
    """In an evaluation a joint the policy drove past its limit is a failed episode: the
    arm is braked to rest, the episode recorded with why it ended, and the run completes."""
    d = MiniDriver("pastlimit-eval")
    try:
        proc = subprocess.Popen(
            [
                sys.executable, "-m", "civil.runtime.evaluate", "--attach", "--robot",
                d.keys.robot, "--zenoh-endpoint", d.settings.endpoint, "--episodes", "1",
                "--json", "--no-progress", "--plot", str(tmp_path / "p.png"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        when_commanding(d, 100, lambda: d.push_joint(3, FRANKA.q_max[3] + 0.02))
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err[-2000:]
        s = last_json(out)
        assert s["stopped_by"] is None and s["episodes"] == 1 and s["successes"] == 0, s
        assert s["per_episode"][0]["ended_by"] == "joint_limit", s
        assert "episode 0 failed" in err and "joint 4" in err
        time.sleep(0.3)
        cmds = d.commands()
        assert cmds and abs(cmds[-1].command.dq).max() < 1e-4  # the arm at rest
    finally:
        d.close()


def _civil_run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "civil.runtime.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )


@pytest.mark.parametrize(
    ("args", "said"),
    [
        (("--episodes", "-1"), "--episodes must be at least 1"),
        (("--episodes", "0"), "--episodes must be at least 1"),
        (("--seed", "-3"), "--seed must be"),
    ],
)
def test_bad_counts_are_one_line(args: tuple[str, ...], said: str) -> None:
    r = _civil_run(*args)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and said in r.stderr, r.stderr


def test_rerun_spawn_without_a_viewer_or_a_display_is_one_line(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = _civil_run("--rerun", "spawn", env={**env, "PATH": str(tmp_path)})
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "on PATH" in r.stderr, r.stderr
    viewer = tmp_path / "rerun"
    viewer.write_text("#!/bin/sh\nsleep 600\n")
    viewer.chmod(0o755)
    t0 = time.monotonic()
    r = _civil_run("--rerun", "spawn", env={**env, "PATH": str(tmp_path)})
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "display" in r.stderr, r.stderr
    assert time.monotonic() - t0 < 30.0


def test_rerun_serve_listens_on_this_computer_only() -> None:
    port = int(free_endpoint().rsplit(":", 1)[1])
    telemetry = Telemetry(TelemetrySettings(mode="serve", grpc_port=port), None, None)
    try:
        out = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True).stdout
        listening = [line.split()[3] for line in out.splitlines() if f":{port}" in line]
        assert listening == [f"127.0.0.1:{port}"], listening
    finally:
        telemetry.close(timeout=2.0)


def test_a_camera_that_never_sends_is_named_in_one_line() -> None:
    d = MiniDriver("nocamera", cameras=("static",))
    try:
        proc = civil_run_attached(d, "--episodes", "1")
        _out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err[-2000:]
        assert err.count("\n") == 1 and "['ego']" in err, err
    finally:
        d.close()


def test_a_driver_whose_robot_has_another_joint_count_is_refused_before_anything_moves() -> None:
    """ROBOT_INFO of a six-joint arm: one line naming the mismatch, exit 2, no command."""
    from civil.runtime.protocol import RobotInfo

    six = RobotInfo("six", *(np.full(6, v) for v in (-1.0, 1.0, 1.0, 5.0, 100.0)))
    d = MiniDriver("sixjoints", info=six)
    try:
        proc = civil_run_attached(d, "--episodes", "1")
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, err[-2000:]
        assert "has 6 joints, this runtime drives 7" in err and "Traceback" not in err, err
        assert err.strip().count("\n") == 0, err
        assert d.commands() == []
    finally:
        d.close()


def test_the_runtime_plans_within_the_drivers_stricter_velocity_limits() -> None:
    """A driver that says its joints go at most 0.15 rad/s (a speed fraction it was started
    with): every command the runtime sends stays within it, and the arm does move."""
    from dataclasses import replace

    from civil.runtime.limits import robot_info_from_limits

    slow = replace(FRANKA, dq_max=np.full(7, 0.15))
    d = MiniDriver("slowarm", info=robot_info_from_limits("slow", slow))
    try:
        proc = civil_run_attached(d, "--episodes", "1")
        when_commanding(d, 250, lambda: os.kill(proc.pid, signal.SIGINT))
        _, err = proc.communicate(timeout=120)
        speeds = np.array([np.abs(r.command.dq).max() for r in d.commands()])
        assert len(speeds) >= 250, err[-2000:]
        assert speeds.max() <= 0.15 + 1e-9, speeds.max()
        assert speeds.max() > 0.05  # the policy moved the arm, within the driver's limits
    finally:
        d.close()
