"""The PyBullet Franka driver over real Zenoh on loopback, in a real civil-sim process."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from civil.runtime.limits import FRANKA
from civil.runtime.protocol import (
    MAX_TTL_S,
    CameraFrame,
    DriverMode,
    DriverStatus,
    JointState,
    JointVelocityCommand,
    ProtocolError,
    SceneState,
)
from civil.runtime.transport import Latest
from civil.sim_robot.driver import parse_reset
from civil.sim_robot.scene import ObjectSpec, Scene, SceneError
from civil.sim_robot.tasks import ScenarioError
from tests.conftest import DriverProcess, reset, start_driver

# The simulated Franka renders its cameras and the runtime keeps its policy rate in real
# time: README's test command runs these alone, after the rest have run on both cores.
pytestmark = pytest.mark.realtime


class Recorder:
    """Every message received on a key, with local receipt times."""

    def __init__(self, session, key: str, decode) -> None:
        self.items: list = []
        self.times: list[float] = []
        self._lock = threading.Lock()
        self.sub = Latest(session, key, decode, on_message=self._add)

    def _add(self, msg) -> None:
        with self._lock:
            self.items.append(msg)
            self.times.append(time.monotonic())

    def since(self, t0: float) -> list:
        with self._lock:
            return [m for m, t in zip(self.items, self.times, strict=True) if t >= t0]


def stream(
    session,
    key: str,
    dq: np.ndarray,
    seconds: float,
    ttl: float = 0.1,
    gripper: float = 0.0,
    seq0: int = 0,
) -> int:
    """Publish dq at 100 Hz for ``seconds``; return the last seq used."""
    pub = session.declare_publisher(key)
    seq = seq0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        seq += 1
        pub.put(
            JointVelocityCommand(
                seq=seq, time=time.time(), ttl=ttl, dq=dq, gripper=gripper
            ).encode()
        )
        time.sleep(0.01)
    pub.undeclare()
    return seq


def test_states_and_frames_at_the_configured_rates(driver: DriverProcess, session) -> None:
    states = Recorder(session, driver.keys.state, JointState.decode)
    static = Recorder(session, driver.keys.camera("static"), CameraFrame.decode)
    ego = Recorder(session, driver.keys.camera("ego"), CameraFrame.decode)
    # The steady rates: from the first frame on (the render process may still be starting
    # when the driver's first joint state comes).
    deadline = time.monotonic() + 60.0
    while not (static.times and ego.times) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    # Over 6 s: the renderer's rate dips for a second at a time (8-9 frames in one second
    # on an idle machine, the two cameras take about half a core at 10 Hz).
    window = 6.0
    t0 = time.monotonic()
    time.sleep(window)
    t1 = time.monotonic()
    n_state = len([t for t in states.times if t0 <= t < t1])
    n_static = len([t for t in static.times if t0 <= t < t1])
    n_ego = len([t for t in ego.times if t0 <= t < t1])
    assert 120 * window * 0.8 <= n_state <= 120 * window * 1.2
    assert 10 * window * 0.8 <= n_static <= 10 * window * 1.2, n_static
    assert 10 * window * 0.8 <= n_ego <= 10 * window * 1.2, n_ego
    f = static.items[-1]
    assert (f.height, f.width, f.pixels.shape) == (200, 200, (200, 200, 3))
    assert ego.items[-1].pixels.shape == (84, 84, 3)
    assert f.pixels.std() > 5  # an actual picture, not a blank buffer
    seqs = [s.seq for s in states.items]
    assert seqs == sorted(seqs)


def test_positive_velocity_moves_a_joint_positive(driver: DriverProcess, session) -> None:
    reset(session, driver.keys)
    states = Latest(session, driver.keys.state, JointState.decode)
    time.sleep(0.2)
    q0 = states.get()[0].q.copy()
    dq = np.zeros(7)
    dq[0] = 0.5
    stream(session, driver.keys.command, dq, 1.0)
    q1 = states.get()[0].q
    assert q1[0] - q0[0] > 0.3  # ~0.5 rad/s for 1 s, less the ramps
    assert np.all(np.abs(q1[1:] - q0[1:]) < 0.05)


def test_watchdog_stops_the_arm_within_acceleration_limits(driver: DriverProcess, session) -> None:
    reset(session, driver.keys)
    states = Recorder(session, driver.keys.state, JointState.decode)
    status = Recorder(session, driver.keys.status, DriverStatus.decode)
    dq = np.array([1.0, 0.0, 0.0, 0.0, 1.5, 0.0, 0.0])
    ttl = 0.1
    stream(session, driver.keys.command, dq, 1.0, ttl=ttl)
    t_stop = time.monotonic()
    time.sleep(1.0)
    after = states.since(t_stop)
    # At rest (and reported so) well inside ttl + the time to brake from 1.5 rad/s.
    brake_s = ttl + float(np.max(np.abs(dq) / FRANKA.ddq_max)) + 0.1
    rest = [s for s in after if np.all(np.abs(s.dq) < 1e-2)]
    assert rest, "arm never came to rest"
    t_rest = states.times[states.items.index(rest[0])] - t_stop
    assert t_rest < brake_s + 0.1
    modes = [s.mode for s in status.since(t_stop)]
    assert DriverMode.STOPPING in modes and DriverMode.STOPPED in modes
    assert status.since(t_stop)[-1].watchdog_tripped
    # Accelerations measured from the published velocities stay inside the Franka limits.
    window = [s for s in states.items if s.time >= after[0].time - 0.2]
    t = np.array([s.time for s in window])
    v = np.array([s.dq for s in window])
    acc = np.diff(v, axis=0) / np.diff(t)[:, None]
    assert np.all(np.abs(acc) <= FRANKA.ddq_max * 1.25), np.abs(acc).max(axis=0)


def test_joint_limits_are_never_crossed(driver: DriverProcess, session) -> None:
    reset(session, driver.keys)
    states = Recorder(session, driver.keys.state, JointState.decode)
    # Joint 4's upper limit is -0.0698 rad (home -2.356) and joint 1's lower limit is
    # -2.8973 rad (home 0): drive both hard past their limits.
    dq = np.array([-2.175, 0.0, 0.0, 2.175, 0.0, 0.0, 0.0])
    stream(session, driver.keys.command, dq, 2.5)
    q = np.array([s.q for s in states.items])
    assert q[:, 3].max() <= FRANKA.q_max[3] + 1e-3
    assert q[:, 0].min() >= FRANKA.q_min[0] - 1e-3
    assert q[-1, 3] > FRANKA.q_max[3] - 0.1  # it did get there
    assert q[-1, 0] < FRANKA.q_min[0] + 0.1
    dqs = np.array([s.dq for s in states.items])
    assert np.all(np.abs(dqs) <= FRANKA.dq_max * 1.05)


def test_velocity_commands_are_clamped_to_franka_limits(driver: DriverProcess, session) -> None:
    reset(session, driver.keys)
    states = Recorder(session, driver.keys.state, JointState.decode)
    stream(session, driver.keys.command, np.array([9.0, 0, 0, 0, 0, 0, 0]), 0.6)
    v = np.array([s.dq[0] for s in states.items])
    assert v.max() <= FRANKA.dq_max[0] * 1.05
    assert v.max() > FRANKA.dq_max[0] * 0.8


def test_reset_loads_the_given_scene_and_homes_the_arm(driver: DriverProcess, session) -> None:
    stream(session, driver.keys.command, np.array([0.5, 0, 0, 0, 0, 0, 0]), 0.5)
    scene = Scene(
        name="two",
        objects=(ObjectSpec("only block", position=(0.4, 0.2, 0.025), rgba=(1, 0, 0, 1)),),
    )
    reply = reset(session, driver.keys, scene.to_json(), seq=42)
    assert reply.ok and reply.seq == 42 and reply.episode >= 1
    time.sleep(0.3)
    state = Latest(session, driver.keys.state, JointState.decode).wait(2.0)
    assert np.allclose(state.q, [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785], atol=0.02)
    assert state.gripper_width == pytest.approx(0.08, abs=0.005)
    bad = reset(session, driver.keys, '{"objects": [{"name": "x", "shape": "cone"}]}', seq=43)
    assert not bad.ok and "shape" in bad.message


def test_gripper_closes_and_opens(driver: DriverProcess, session) -> None:
    reset(session, driver.keys)
    states = Latest(session, driver.keys.state, JointState.decode)
    stream(session, driver.keys.command, np.zeros(7), 1.0, gripper=1.0)
    assert states.get()[0].gripper_width < 0.01
    stream(session, driver.keys.command, np.zeros(7), 1.0, gripper=0.0)
    assert states.get()[0].gripper_width > 0.07


def test_malformed_commands_are_dropped_and_the_driver_keeps_going(
    driver: DriverProcess, session
) -> None:
    reset(session, driver.keys)
    states = Latest(session, driver.keys.state, JointState.decode)
    pub = session.declare_publisher(driver.keys.command)
    good = JointVelocityCommand(
        seq=1, time=time.time(), ttl=0.1, dq=np.zeros(7), gripper=0.0
    ).encode()
    for junk in (b"", b"garbage", good[:-4], good[:2] + b"\x09" + good[3:]):
        pub.put(junk)
    time.sleep(0.2)
    q0 = states.get()[0].q.copy()
    stream(session, driver.keys.command, np.array([0, 0, 0, 0, 0, 0, 0.8]), 0.8)
    assert states.get()[0].q[6] - q0[6] > 0.3
    assert driver.proc.poll() is None


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_driver_exits_within_a_second_on_signals(sig: str) -> None:
    import signal

    d = start_driver(robot=f"sig{sig.lower()}")
    took = d.stop(getattr(signal, sig))
    assert d.proc.returncode == 0, d.proc.stderr.read().decode()[-1000:]
    assert took < 1.0


def test_terminating_the_render_process_ends_a_render_waiting_on_it() -> None:
    """How the driver shuts down promptly when signalled while its render process starts."""
    import pybullet as pb

    from civil.sim_robot.renderer import RenderProcess
    from civil.sim_robot.tasks import sample_scenario
    from civil.sim_robot.world import World

    scene = sample_scenario("pick", "test", 0).scene
    client = pb.connect(pb.DIRECT)
    poses = World.create(client, scene).poses()
    pb.disconnect(client)
    # An attempt whose first frame came before the terminate (a fast start) shows nothing:
    # it is tried again, up to 5 times.
    for _ in range(5):
        render = RenderProcess(scene)
        raised: list[BaseException] = []
        rendered: list[bool] = []

        def first_frame(render=render, raised=raised, rendered=rendered) -> None:
            try:
                render.render(poses)
                rendered.append(True)
            except (EOFError, OSError) as exc:
                raised.append(exc)

        waiter = threading.Thread(target=first_frame)
        waiter.start()
        time.sleep(0.01)  # the process is still starting, the thread blocked on its frame
        t0 = time.monotonic()
        render.terminate()
        waiter.join(timeout=2.0)
        took = time.monotonic() - t0
        render.close()
        if not rendered:
            break
    assert not rendered, "every render process drew its first frame within 10 ms"
    assert not waiter.is_alive() and len(raised) == 1
    assert not render.alive
    assert took < 0.5


def test_reset_accepts_a_task_scenario(driver: DriverProcess, session) -> None:
    from civil.sim_robot.tasks import sample_scenario

    scenario = sample_scenario("stack", "test", 4)
    status = Recorder(session, driver.keys.status, DriverStatus.decode)
    reply = reset(session, driver.keys, scenario.to_json(), seq=7)
    assert reply.ok, reply.message
    time.sleep(0.5)
    state = Latest(session, driver.keys.state, JointState.decode).wait(2.0)
    assert state.gripper_width == pytest.approx(0.05, abs=0.006)  # the red block is held
    last = status.items[-1]
    assert last.episode == reply.episode and not last.success and last.mode is DriverMode.IDLE
    doc = scenario.to_dict()
    doc["target"] = "purple cow"
    bad = reset(session, driver.keys, json.dumps(doc), seq=8)
    assert not bad.ok and "purple cow" in bad.message


def test_scene_states_follow_a_lifted_object_and_the_next_scene(
    driver: DriverProcess, session
) -> None:
    """SCENE_STATE at its rate, stamped with the episode: the held red block of a stack
    scenario rises as the arm lifts it while the others stay; after the next reset, the
    next scene's objects where it put them."""
    from civil.sim_robot.tasks import sample_scenario

    scenes = Recorder(session, driver.keys.scene, SceneState.decode)
    scenario = sample_scenario("stack", "test", 4)
    reply = reset(session, driver.keys, scenario.to_json(), seq=11)
    time.sleep(0.3)
    t0 = time.monotonic()
    dq = np.zeros(7)
    dq[1] = -0.4  # the shoulder lifts the arm
    stream(session, driver.keys.command, dq, 1.0, gripper=1.0)
    lifted = [m for m in scenes.since(t0) if m.episode == reply.episode]
    assert 24 * 0.7 <= len(lifted) <= 24 * 1.3, len(lifted)  # 24 Hz for 1 s
    assert [m.seq for m in lifted] == sorted(m.seq for m in lifted)
    assert np.all(np.diff([m.time for m in lifted]) > 0)
    names = [o.name for o in scenario.scene.objects]
    assert all([o.name for o in m.objects] == names for m in lifted)

    def pose(m: SceneState, name: str) -> np.ndarray:
        return np.array(next(o.position for o in m.objects if o.name == name))

    first, last = lifted[0], lifted[-1]
    assert pose(last, "red block")[2] - pose(first, "red block")[2] > 0.05
    for other in (n for n in names if n != "red block"):
        np.testing.assert_allclose(pose(last, other), pose(first, other), atol=2e-3)
    quaternion = np.array(last.objects[0].orientation)
    assert abs(np.linalg.norm(quaternion) - 1.0) < 1e-6

    scene = Scene(name="next", objects=(ObjectSpec("cube", position=(0.45, -0.15, 0.025)),))
    reply = reset(session, driver.keys, scene.to_json(), seq=12)
    t1 = time.monotonic()
    time.sleep(0.5)
    after = [m for m in scenes.since(t1) if m.episode == reply.episode]
    assert after and all([o.name for o in m.objects] == ["cube"] for m in after)
    np.testing.assert_allclose(pose(after[-1], "cube"), (0.45, -0.15, 0.025), atol=2e-3)


def test_a_huge_ttl_is_clamped_to_the_protocol_maximum(driver: DriverProcess, session) -> None:
    """One command with ttl = 1e9 s and then silence: the watchdog stops the arm after
    MAX_TTL_S, not never."""
    reset(session, driver.keys)
    states = Recorder(session, driver.keys.state, JointState.decode)
    status = Recorder(session, driver.keys.status, DriverStatus.decode)
    pub = session.declare_publisher(driver.keys.command)
    dq = np.zeros(7)
    dq[0] = 0.3
    t_sent = time.monotonic()
    pub.put(JointVelocityCommand(seq=1, time=time.time(), ttl=1e9, dq=dq, gripper=0.0).encode())
    pub.undeclare()
    time.sleep(MAX_TTL_S + 1.0)
    moving = [s for s, t in zip(states.items, states.times, strict=True) if t > t_sent]
    assert moving and np.all(np.abs(moving[-1].dq) < 1e-2), moving[-1].dq
    # It moved at most for the clamped ttl plus the ramps at 0.3 rad/s, not for seconds.
    assert abs(moving[-1].q[0] - moving[0].q[0]) < 0.3 * (MAX_TTL_S + 0.2)
    last = status.items[-1]
    assert last.mode is DriverMode.STOPPED and last.watchdog_tripped


@pytest.mark.parametrize(
    ("doc", "said"),
    [
        ('{"sample": {"task": "pick", "split": "test", "seed": -1}}', "0 <= N"),
        ('{"sample": {"task": "pick", "split": "test", "seed": true}}', "0 <= N"),
        ('{"sample": {"task": 3, "split": "test", "seed": 1}}', "sample request"),
        ("[" * 100_000 + "]" * 100_000, "bytes"),
        ("[" * 30_000, "nests"),
        ('{"objects": ' + "[" * 20 + "]" * 20 + "}", "nests"),
        ("[1, 2]", "JSON object"),
        ('{"format": 1, "name": "x", "objects": [1e999]}', "too large for a double"),
        ('{"format": 1, "name": "x", "objects": [7]}', "object 0"),
    ],
)
def test_every_bad_reset_request_gets_an_error_reply(
    driver: DriverProcess, session, doc: str, said: str
) -> None:
    reply = reset(session, driver.keys, doc, seq=5)
    assert not reply.ok and reply.seq == 5 and said in reply.message, reply.message
    assert driver.proc.poll() is None


def test_a_reset_with_20k_objects_is_refused_at_once(driver: DriverProcess, session) -> None:
    objects = [
        {"name": f"b{i}", "shape": "box", "size": [0.05] * 3, "position": [0.5, 0.0, 0.025]}
        for i in range(20_000)
    ]
    doc = json.dumps({"format": 1, "name": "many", "objects": objects})
    t0 = time.monotonic()
    reply = reset(session, driver.keys, doc, seq=6)
    assert not reply.ok and "bytes" in reply.message
    doc = json.dumps({"format": 1, "name": "many", "objects": objects[:65]})
    reply = reset(session, driver.keys, doc, seq=7)
    assert not reply.ok and "at most 64 objects" in reply.message
    assert time.monotonic() - t0 < 2.0
    assert reset(session, driver.keys, seq=8).ok  # and it still serves good ones


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        st.text(max_size=300),
        st.recursive(
            st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
            lambda inner: (
                st.lists(inner, max_size=4)
                | st.dictionaries(
                    st.sampled_from(
                        ["sample", "task", "split", "seed", "scene", "objects", "name", "shape"]
                    )
                    | st.text(max_size=4),
                    inner,
                    max_size=4,
                )
            ),
            max_leaves=30,
        ).map(json.dumps),
    )
)
def test_the_reset_parser_raises_only_its_named_errors(text: str) -> None:
    """Beside the decoders' fuzz test (tests/runtime/test_protocol.py): any document is a
    scene, a scenario, or one of three named errors, which the driver sends back."""
    with contextlib.suppress(ProtocolError, SceneError, ScenarioError):
        parse_reset(text)
