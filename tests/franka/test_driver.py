"""civil-franka against a real franky-sim: the code path a real Franka runs, over real Zenoh
on loopback. franky-sim simulates an FR3; the driver runs at its default --max-speed."""

from __future__ import annotations

import json
import signal
import threading
import time

import numpy as np
import pytest

from civil.franka.launch import FrankaProcess, start_franka, start_franky_sim
from civil.runtime.limits import FR3, query_robot_info, scale_velocity
from civil.runtime.protocol import (
    MAX_TTL_S,
    DriverMode,
    DriverStatus,
    JointState,
    JointVelocityCommand,
    Keys,
    ResetReply,
    ResetRequest,
)
from civil.runtime.transport import Latest, open_client_session
from tests.sim_robot.test_driver import Recorder

pytestmark = pytest.mark.realtime

HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
LIMITS = scale_velocity(FR3, 0.25)  # what civil-franka enforces by default


def stream(session, keys: Keys, dq, seconds: float, gripper: float = 0.0, ttl: float = 0.05):
    """Joint-velocity commands at 250 Hz, as civil-run sends them."""
    pub = session.declare_publisher(keys.command)
    end = time.monotonic() + seconds
    seq = 0
    while time.monotonic() < end:
        seq += 1
        cmd = JointVelocityCommand(
            seq=seq, time=time.time(), ttl=ttl, dq=np.asarray(dq, float), gripper=gripper
        )
        pub.put(cmd.encode())
        time.sleep(0.004)
    pub.undeclare()
    return time.monotonic()


def reset(session, keys: Keys, doc: str = "", seq: int = 1) -> ResetReply:
    replies = list(
        session.get(keys.reset, payload=ResetRequest(seq=seq, scene=doc).encode(), timeout=20.0)
    )
    assert len(replies) == 1 and replies[0].ok is not None, replies
    return ResetReply.decode(replies[0].ok.payload.to_bytes())


def latest_state(session, keys: Keys) -> JointState:
    sub = Latest(session, keys.state, JointState.decode)
    try:
        state = sub.wait(2.0)
        assert state is not None
        return state
    finally:
        sub.close()


def wait_for(session, keys: Keys, ok, robot_s: float, wall_s: float = 90.0) -> JointState:
    """The first joint state ``ok`` accepts, or the last one once ``robot_s`` of the robot's
    clock (franky-sim runs slower than the wall clock on a loaded machine) or ``wall_s``
    of wall time passed."""
    state = latest_state(session, keys)
    start, deadline = state.time, time.monotonic() + wall_s
    while not ok(state) and state.time - start < robot_s and time.monotonic() < deadline:
        time.sleep(0.1)
        state = latest_state(session, keys)
    return state


def test_states_at_100_hz_or_more_and_the_fr3_limits_advertised(
    franka: FrankaProcess, session
) -> None:
    states = Recorder(session, franka.keys.state, JointState.decode)
    time.sleep(0.5)
    t0 = time.monotonic()
    time.sleep(3.0)
    got = states.since(t0)
    assert len(got) >= 3 * 100, f"{len(got) / 3:.0f} Hz"
    seqs = [s.seq for s in got]
    assert seqs == sorted(seqs)
    info = query_robot_info(session, franka.keys)
    assert info is not None and info.model == "fr3" and info.n_joints == 7
    assert np.allclose(info.dq_max, LIMITS.dq_max) and np.allclose(info.q_max, FR3.q_max)


def test_a_velocity_stream_moves_the_joints_its_way_within_the_limits(
    franka: FrankaProcess, session
) -> None:
    assert reset(session, franka.keys).ok
    keys = franka.keys
    before = latest_state(session, keys).q
    states = Recorder(session, keys.state, JointState.decode)
    dq = np.array([0.2, 0.0, 0.0, -0.3, 0.0, 0.0, 0.0])
    t0 = time.monotonic()
    stream(session, keys, dq, 1.0)
    time.sleep(0.3)
    moved = latest_state(session, keys).q - before
    # On a loaded machine franky-sim runs slower than the wall clock (its 1 kHz loop is
    # Python): the joints' velocities are the commanded ones, the distances in 1 s shorter.
    during = np.array([s.dq for s in states.since(t0 + 0.3)][:100])
    assert np.allclose(np.median(during, axis=0), dq, atol=0.02), np.median(during, axis=0)
    assert moved[0] > 0.03 and moved[3] < -0.045, moved
    assert np.all(np.abs(moved[[1, 2, 4, 5, 6]]) < 0.02), moved
    # A command past the velocity limit is clamped to it (0.25 of the FR3's, by default):
    # the joint settles at the limit. On a loaded machine franky-sim's velocity tracking
    # overshoots first (peaks of 0.74 to 0.77 rad/s measured against a 0.655 clamp).
    states = Recorder(session, keys.state, JointState.decode)
    t0 = time.monotonic()
    end = stream(session, keys, [10.0, 0, 0, 0, 0, 0, 0], 1.0)
    time.sleep(0.3)
    got = [(abs(s.dq[0]), t) for s, t in zip(states.items, states.times, strict=True) if t >= t0]
    held = np.median([v for v, t in got if end - 0.15 <= t <= end])
    assert 0.9 * LIMITS.dq_max[0] < held <= 1.05 * LIMITS.dq_max[0], held
    assert max(v for v, _ in got) <= 1.25 * LIMITS.dq_max[0]


def test_the_watchdog_stops_the_arm_within_the_limits(franka: FrankaProcess, session) -> None:
    keys = franka.keys
    assert reset(session, keys, seq=2).ok
    states = Recorder(session, keys.state, JointState.decode)
    status = Recorder(session, keys.status, DriverStatus.decode)
    v = 0.4
    last = stream(session, keys, [v, 0, 0, 0, 0, 0, 0], 0.8)
    time.sleep(1.0)
    after = [(s, t) for s, t in zip(states.items, states.times, strict=True) if t >= last]
    assert after, "no states after the commands stopped"
    assert max(abs(s.dq[0]) for s, _ in after[:3]) > 0.5 * v  # it was moving
    # Joint 1 only: franky-sim's joint 7 chatters at its 12 Nm limit (about 0.08 rad/s)
    # whenever no motion runs, which a real FR3 does not.
    rest = next(t for s, t in after if abs(s.dq[0]) < 0.01)
    # ttl (50 ms), then a ramp of v / ddq_max + ddq_max / dddq_max (42 ms of the robot's
    # time: up to 2.5 times that on the wall clock where franky-sim runs slow), delivery.
    assert rest - last <= 0.05 + 2.5 * 0.042 + 0.15, f"at rest {1e3 * (rest - last):.0f} ms later"
    dq1 = np.array([s.dq[0] for s, _ in after])
    t = np.array([s.time for s, _ in after])
    # Per wall-clock second: at most the robot's own deceleration (equal where the
    # simulator keeps real time), within the limit with room for the states' timing jitter.
    decel = np.abs(np.diff(dq1)) / np.maximum(np.diff(t), 1e-3)
    assert decel.max() <= 1.5 * FR3.ddq_max[0], decel.max()
    modes = [m.mode for m in status.items]
    assert DriverMode.STOPPING in modes and modes[-1] is DriverMode.STOPPED
    assert status.items[-1].watchdog_tripped


def test_the_gripper_closes_and_opens_with_the_commands(franka: FrankaProcess, session) -> None:
    keys = franka.keys
    assert reset(session, keys, seq=3).ok
    width = latest_state(session, keys).gripper_width
    assert width > 0.07  # the reset opened it
    stream(session, keys, np.zeros(7), 2.0, gripper=1.0)
    # 8 cm at 0.05 m/s: 1.6 s of the robot's clock; 4 s allowed.
    closed = wait_for(session, keys, lambda s: s.gripper_width <= 0.01, robot_s=4.0)
    assert closed.gripper_width <= 0.01  # closed on nothing
    stream(session, keys, np.zeros(7), 2.0, gripper=0.0)
    opened = wait_for(session, keys, lambda s: s.gripper_width >= 0.07, robot_s=4.0)
    assert opened.gripper_width >= 0.07


def test_reset_reaches_its_configuration_and_refuses_what_it_cannot(
    franka: FrankaProcess, session
) -> None:
    keys = franka.keys
    target = HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.2, -0.2, 0.3])
    reply = reset(session, keys, json.dumps({"q": target.tolist()}), seq=4)
    assert reply.ok, reply.message
    assert np.max(np.abs(latest_state(session, keys).q - target)) < 0.02
    reply = reset(session, keys, "", seq=5)
    assert reply.ok and reply.episode > 0 and not reply.message.startswith("{")
    assert np.max(np.abs(latest_state(session, keys).q - HOME)) < 0.02
    past = HOME.copy()
    past[0] = FR3.q_max[0] + 0.1
    for doc, why in (
        (json.dumps({"q": past.tolist()}), "outside the limits"),
        ('{"q": [1, 2]}', "7 numbers"),
        ("[1", "not valid JSON"),
    ):
        reply = reset(session, keys, doc, seq=6)
        assert not reply.ok and why in reply.message


def test_a_lost_server_is_a_fault_with_its_error_and_sigterm_still_exits() -> None:
    sim = start_franky_sim()
    driver = start_franka(sim, "frfault")
    session = open_client_session(driver.settings)
    try:
        status = Latest(session, driver.keys.status, DriverStatus.decode)
        assert status.wait(2.0) is not None
        commands = threading.Thread(
            target=stream, args=(session, driver.keys, [0.2, 0, 0, 0, 0, 0, 0], 3.0)
        )
        commands.start()
        time.sleep(1.0)
        sim.proc.send_signal(signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            st, _ = status.get()
            if st is not None and st.mode is DriverMode.FAULT:
                break
            time.sleep(0.05)
        commands.join()
        st, _ = status.get()
        assert st is not None and st.mode is DriverMode.FAULT, st
        assert st.last_error, "FAULT without its error text"
        reply = reset(session, driver.keys, "", seq=1)
        assert not reply.ok and "recover" in reply.message
        took, out = driver.stop()
        assert driver.proc.returncode == 0 and took < 5.0
        assert json.loads(out.strip().splitlines()[-1])["faults"] >= 1
    finally:
        session.close()
        if driver.proc.poll() is None:
            driver.proc.kill()
        sim.kill()


def test_sigterm_brings_the_arm_to_rest_before_exit(franky_sim, franka: FrankaProcess) -> None:
    """Last in this module: it ends the module's driver (franky-sim serves one client)."""
    import franky

    session = open_client_session(franka.settings)
    try:
        pub = session.declare_publisher(franka.keys.command)
        for seq in range(1, 150):
            dq = np.array([0.3 if seq < 120 else -0.3, 0, 0, 0, 0, 0, 0])
            cmd = JointVelocityCommand(seq=seq, time=time.time(), ttl=MAX_TTL_S, dq=dq, gripper=0)
            pub.put(cmd.encode())
            time.sleep(0.004)
        took, _ = franka.stop()
        assert franka.proc.returncode == 0 and took < 5.0
        robot = franky.Robot(franky_sim.host, realtime_config=franky.RealtimeConfig.Ignore)
        state = robot.state
        assert np.all(np.abs(state.dq[:6]) < 0.01), state.dq  # joint 7: see the watchdog test
    finally:
        session.close()
