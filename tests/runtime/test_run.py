"""civil-run end to end: the shipped model drives the simulator over Zenoh; every safety
stop brings the arm to rest within the limits and says why."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from civil.common.digest import sha256_file
from civil.runtime.app import SHIPPED_MODEL, RunSettings, reset_robot, run
from civil.runtime.controller import ArmController
from civil.runtime.limits import FRANKA
from civil.runtime.model_dir import META_FILE, ModelDirError, verify
from civil.runtime.protocol import JointState, JointVelocityCommand
from civil.runtime.telemetry import EPISODE, EPISODE_TICK, TelemetrySettings
from civil.runtime.transport import Latest, open_client_session
from tests.conftest import DriverProcess, start_driver
from tests.runtime.test_telemetry import (
    assert_robot_tree,
    assert_scene_frames_hang_from_the_base,
    column_values,
    fake_viewer,
    read_recording,
    row_values,
    stop_fake_viewer,
)

# The simulated Franka renders its cameras and the runtime keeps its policy rate in real
# time: README's test command runs these alone, after the rest have run on both cores.
pytestmark = pytest.mark.realtime


def run_module(module: str, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout
    )


def civil_run(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return run_module("civil.runtime.cli", *args, timeout=timeout)


# The safety stops a loaded 2-core machine can cause by itself, another stop than the one a
# test is about: the runtime's controller thread kept past the ttl (the telemetry thread's
# Python holds the GIL for much of each tick; once 130 ms), or the driver's process kept
# from taking the commands in time (its watchdog's stop; once, in a CI run, two steps into
# an episode).
DEADLINE_STOPS = ("command_gap", "driver_watchdog")


def stopped_by_a_deadline(output: str) -> bool:
    """Whether civil-run's output says one of :data:`DEADLINE_STOPS` stopped the arm."""
    return any(f"arm stopped ({reason})" in output for reason in DEADLINE_STOPS)


def civil_run_past_command_gaps(
    *args: str, attempts: int = 3, timeout: float = 240
) -> subprocess.CompletedProcess:
    """civil-run, run again (up to ``attempts`` runs) while one of :data:`DEADLINE_STOPS`
    stopped it. The last run is returned, such a stop's included."""
    for _ in range(attempts):
        r = civil_run(*args, timeout=timeout)
        if r.returncode != 1 or not stopped_by_a_deadline(r.stderr):
            break
    return r


def last_json(out: str) -> dict:
    return json.loads([line for line in out.splitlines() if line.startswith("{")][-1])


def test_shipped_model_is_valid_and_current() -> None:
    meta, sessions = verify(SHIPPED_MODEL)
    assert (
        meta.task == "pick"
        and meta.method == "civil"
        and set(sessions) == {"static_encoder", "ego_encoder", "policy"}
    )


def test_shipped_model_drives_the_simulator_through_an_episode(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    r = civil_run_past_command_gaps(
        "--robot", "sim", "--episodes", "1", "--seed", "3", "--json", "--rerun", f"save:{rrd}"
    )
    assert r.returncode == 0, r.stderr[-3000:]
    s = last_json(r.stdout)
    for key in (
        "episodes",
        "successes",
        "success_rate",
        "steps",
        "policy_tick_ms_p50",
        "policy_tick_ms_p99",
        "loop_jitter_ms_p99",
        "deadline_misses",
        "telemetry_dropped",
        "stopped_by",
    ):
        assert key in s
    assert s["episodes"] == 1 and s["steps"] > 5 and s["stopped_by"] is None
    assert s["model_precision"] == "float32" and s["model_calibration"] is None
    assert s["policy_tick_ms_p99"] < 100.0  # well inside the 100 ms policy period
    # The encoders ran on their threads as frames arrived: their time is apart from the
    # tick's, and the frame the features came from is at most a frame period older than the
    # newest one (cameras at 10 Hz).
    assert 0 < s["encode_static_ms_p50"] < 100 and 0 < s["encode_ego_ms_p50"] < 100, s
    assert s["feature_age_ms_p50"] - s["frame_age_ms_p50"] < 100, s
    assert s["frame_to_target_ms_p50"] >= s["feature_age_ms_p50"], s
    # Every command reached the driver (reliable, congestion control block), none lost.
    drv = s["driver"]
    assert s["commands_sent"] > 250 and s["command_put_errors"] == 0, s
    assert drv["commands_missed"] == 0 and drv["commands_malformed"] == 0, drv
    assert drv["commands_received"] == s["commands_sent"], (drv, s["commands_sent"])
    # The recording is valid and holds what a person watching needs.
    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    verify_rrd = subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify_rrd.returncode == 0, verify_rrd.stderr[-2000:]
    printed = subprocess.run(
        [rerun, "rrd", "print", "--verbose", str(rrd)], capture_output=True, text=True
    ).stdout
    for entity in (
        "/world/static_camera/image",
        "/world/hand_camera/image",
        "/world/scene/red_block",
        "/world/static_camera/markers",
        "/robot/q",
        "/robot/dq/target",
        "/robot/dq/smoothed",
        "/robot/gripper/width_m",
        "/latency/encode_static",
        "/latency/encode_ego",
        "/latency/feature_age",
        "/latency/deadline_miss",
        "/events",
        "/world/robot",
    ):
        assert entity in printed, entity
    # Read back with the SDK: the meshes resolved, one frame tree, the episode timeline and
    # the run's outcome among the events.
    rec = read_recording(rrd)
    assert_robot_tree(rec)
    assert {EPISODE, EPISODE_TICK} <= rec["/robot/q"]["timelines"]
    assert "EncodedImage:blob" in rec["/world/static_camera/image"]["columns"]  # JPEG
    # The fingers stay inside the URDF's limits: no warning per tick.
    assert "outside limits" not in r.stderr, r.stderr[-2000:]
    texts = str(column_values(rec["/events"], "TextLog:text"))
    assert "run completed" in texts and ("success" in texts or "time limit" in texts)
    # The simulator's object poses move the scene live: the red block, which the arm
    # grasps, is logged again and again during the episode, in its own frame under the base.
    assert s["scene_poses_dropped"] == 0
    block = row_values(rec["/world/scene/red_block"], "time", "Transform3D:translation")
    assert len(block) > 5, block
    heights = [p[2] for _, p in block]
    if s["successes"] == 1:  # lifted
        assert max(heights) - heights[0] > 0.03, heights
    assert_scene_frames_hang_from_the_base(rec)


def _attach(driver: DriverProcess, model: Path, **kw) -> RunSettings:
    return RunSettings(
        model=model,
        robot=driver.keys.robot,
        attach=True,
        zenoh_endpoint=driver.settings.endpoint,
        **kw,
    )


class Watch:
    """Records the joint states a driver publishes and the commands it receives."""

    def __init__(self, driver: DriverProcess) -> None:
        self.session = open_client_session(driver.settings)
        self.states: list[JointState] = []
        self.commands: list[JointVelocityCommand] = []
        self._subs = [
            Latest(
                self.session, driver.keys.state, JointState.decode, on_message=self.states.append
            ),
            Latest(
                self.session,
                driver.keys.command,
                JointVelocityCommand.decode,
                on_message=self.commands.append,
            ),
        ]

    def close(self) -> None:
        self.session.close()


def _assert_stopped_within_limits(w: Watch, period: float = 1.0 / 250.0) -> None:
    """The command stream stayed inside the velocity and acceleration limits and ended at
    rest; the arm itself came to rest."""
    cmds = sorted(w.commands, key=lambda c: c.seq)
    v = np.array([c.dq for c in cmds])
    assert len(v) > 10
    assert np.all(np.abs(v) <= FRANKA.dq_max + 1e-9)
    # One controller cycle per seq. The watcher can miss commands (they reach it through
    # the driver's router, which a paused driver holds up), so divide by the seq gap.
    gaps = np.diff([c.seq for c in cmds])[:, None]
    acc = np.diff(v, axis=0) / (gaps * period)  # the controller's nominal cycle
    assert np.all(np.abs(acc) <= FRANKA.ddq_max * (1 + 1e-6) + 1e-6), np.abs(acc).max(axis=0)
    assert np.allclose(v[-1], 0.0, atol=1e-4), "the last command is not rest"
    # The arm follows its last command with the simulator's lag, which on a loaded machine
    # is more than a fixed sleep: wait (a bounded time) for the measured joint velocities.
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not np.all(np.abs(w.states[-1].dq) < 2e-2):
        time.sleep(0.05)
    assert np.all(np.abs(w.states[-1].dq) < 2e-2), f"the arm is not at rest: {w.states[-1].dq}"


def _watched_run(d: DriverProcess, settings: RunSettings, attempts: int = 3):
    """Run with a fresh Watch; a run the loaded machine stopped by itself (one of
    :data:`DEADLINE_STOPS`) is run again, up to `attempts`."""
    for _ in range(attempts):
        w = Watch(d)
        summary = run(settings)
        time.sleep(0.5)
        if summary.stopped_by not in DEADLINE_STOPS:
            return summary, w
        _assert_stopped_within_limits(w)  # that stop too is under the limits
        w.close()
    return summary, w


def test_across_a_reset_the_controller_streams_the_gripper_the_scenario_sets() -> None:
    """The controller streams a command every cycle, and each carries the gripper's state:
    across a reset it must carry the reset's, or the driver opens the gripper on the red
    block a stack scenario starts holding (or closes it on nothing for pick)."""
    d = start_driver(robot="gripbot")
    session = open_client_session(d.settings)
    try:
        states = Latest(session, d.keys.state, JointState.decode)
        controller = ArmController(session, d.keys, states)
        controller.start()
        held, open_ = 0.05, 0.08  # m: the red block between the fingers; fingers open
        for seq, (task, width) in enumerate(
            (("stack", held), ("pick", open_), ("stack", held)), start=1
        ):
            controller.stop_motion()
            doc = json.dumps({"sample": {"task": task, "split": "test", "seed": seq}})
            reply, meta = reset_robot(session, d.keys, controller, doc, seq)
            assert reply.ok and meta["task"] == task, reply.message
            assert controller.gripper_closed is (task == "stack")
            # Time for fingers opening or closing on a wrong command to get there.
            time.sleep(0.6)
            state, _ = states.get()
            assert state.gripper_width == pytest.approx(width, abs=0.006), (task, state)
        # Silent means silent: no command goes out inside the block, and the stream resumes.
        seqs: list[int] = []
        commands = Latest(
            session,
            d.keys.command,
            JointVelocityCommand.decode,
            on_message=lambda c: seqs.append(c.seq),
        )
        time.sleep(0.2)
        assert len(seqs) > 10
        with controller.silent():
            time.sleep(0.05)  # a command already on the wire
            quiet = len(seqs)
            time.sleep(0.3)
            assert len(seqs) == quiet
        time.sleep(0.2)
        assert len(seqs) > quiet + 10
        commands.close()
        controller.close()
    finally:
        session.close()
        d.stop()


def test_killing_the_driver_stops_with_driver_lost() -> None:
    d = start_driver(robot="killme")
    w = Watch(d)

    def kill_mid_episode() -> None:
        # Kill once the runtime has been commanding for about a second, not at a fixed
        # time: a good policy may finish an episode in under four seconds.
        deadline = time.monotonic() + 120.0
        while len(w.commands) < 250 and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(d.proc.pid, signal.SIGKILL)

    threading.Thread(target=kill_mid_episode, daemon=True).start()
    summary = run(_attach(d, SHIPPED_MODEL, episodes=5))
    assert summary.stopped_by in ("driver_lost", "stale_state"), summary.stop_detail
    assert summary.episodes < 5
    d.proc.wait()
    w.close()


def test_a_video_file_camera_that_ends_stops_the_arm_within_limits(tmp_path: Path) -> None:
    import cv2

    video = tmp_path / "static.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    for i in range(25):  # 2.5 s of frames
        frame = np.full((240, 320, 3), 60 + 4 * i, np.uint8)
        cv2.rectangle(frame, (100 + i, 80), (140 + i, 120), (20, 20, 200), -1)
        writer.write(frame)
    writer.release()
    d = start_driver(robot="camstop")
    try:
        settings = _attach(d, SHIPPED_MODEL, episodes=1, cameras=(("static", str(video)),))
        summary, w = _watched_run(d, settings)
        assert summary.stopped_by == "stale_camera", summary.stop_detail
        assert summary.steps >= 10  # it did run on the file's frames first
        _assert_stopped_within_limits(w)
        w.close()
    finally:
        d.stop()


def _nan_model(tmp_path: Path) -> Path:
    """The shipped model with its policy's output multiplied by NaN (and its hash updated)."""
    import onnx
    from onnx import helper

    out = tmp_path / "nan-model"
    shutil.copytree(SHIPPED_MODEL, out)
    path = out / "policy.onnx"
    m = onnx.load(str(path))
    old = m.graph.output[0].name
    m.graph.node.extend(
        [
            helper.make_node(
                "Constant",
                [],
                ["nan_c"],
                value=helper.make_tensor("nan_v", onnx.TensorProto.FLOAT, [], [float("nan")]),
            ),
            helper.make_node("Mul", [old + "_raw", "nan_c"], [old]),
        ]
    )
    for node in m.graph.node:
        node.output[:] = [
            old + "_raw" if o == old and node.op_type != "Mul" else o for o in node.output
        ]
    onnx.save(m, str(path))
    doc = json.loads((out / META_FILE).read_text())
    doc["graphs"]["policy"]["sha256"] = sha256_file(path)
    (out / META_FILE).write_text(json.dumps(doc))
    return out


def test_a_model_returning_nan_stops_the_arm_within_limits(tmp_path: Path) -> None:
    model = _nan_model(tmp_path)
    d = start_driver(robot="nanbot")
    try:
        summary, w = _watched_run(d, _attach(d, model, episodes=1, retries=3))
        assert summary.stopped_by == "model_nan", summary.stop_detail
        assert summary.retried == []  # a fault of the model is never run again
        _assert_stopped_within_limits(w)
        w.close()
    finally:
        d.stop()


def test_an_episode_stopped_by_a_paused_driver_is_run_again_with_retries() -> None:
    """A driver frozen for a second mid-episode (as a loaded machine can) makes its joint
    states and frames stale: the arm stops under the limits, and with retries the episode
    is run again from its reset and the evaluation ends with every episode done."""
    d = start_driver(robot="pausebot")
    try:
        w = Watch(d)

        def moving() -> bool:  # the policy is driving the arm: an episode is under way
            return any(np.abs(c.dq).max() > 0.05 for c in w.commands[-25:])

        def pause_once() -> None:
            deadline = time.monotonic() + 120.0
            while not moving() and time.monotonic() < deadline:
                time.sleep(0.02)
            os.kill(d.proc.pid, signal.SIGSTOP)
            time.sleep(1.2)
            os.kill(d.proc.pid, signal.SIGCONT)

        threading.Thread(target=pause_once, daemon=True).start()
        summary = run(_attach(d, SHIPPED_MODEL, episodes=2, seed=3, retries=3))
        assert summary.stopped_by is None, summary.stop_detail
        assert summary.episodes == 2 and len(summary.per_episode) == 2
        assert len(summary.retried) >= 1, summary.retried  # the pause; a loaded machine may add one
        assert summary.retried[0]["reason"] in ("stale_state", "stale_camera", "deadline_misses")
        assert summary.as_json()["retried"] == len(summary.retried)
        time.sleep(0.5)
        _assert_stopped_within_limits(w)
        w.close()
    finally:
        d.stop()


def test_retries_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="retries must be >= 0"):
        RunSettings(retries=-1)


def test_sigterm_stops_the_arm_and_exits_nonzero() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "civil.runtime.cli", "--robot", "sim", "--episodes", "50", "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(12)  # mid-run: 50 episodes take minutes, however good the policy
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, err[-2000:]
    assert last_json(out)["stopped_by"] == "signal"
    assert "arm stopped (signal)" in err


def test_a_tampered_model_is_refused_before_anything_moves(tmp_path: Path) -> None:
    model = tmp_path / "m"
    shutil.copytree(SHIPPED_MODEL, model)
    doc = json.loads((model / META_FILE).read_text())
    doc["common"]["history"] = 2
    (model / META_FILE).write_text(json.dumps(doc))
    with pytest.raises(ModelDirError):
        verify(model)
    r = civil_run("--robot", "sim", "--model", str(model), timeout=60)
    assert r.returncode == 2 and "model refused" in r.stderr and r.stderr.count("\n") == 1


def test_bad_arguments_give_one_line(tmp_path: Path) -> None:
    r = civil_run("--rerun", "bogus", timeout=60)
    assert r.returncode == 2 and "--rerun must be" in r.stderr
    r = civil_run("--camera", "static", timeout=60)
    assert r.returncode == 2 and "--camera must look like" in r.stderr
    r = civil_run("--camera", "static=/nonexistent.mp4", "--robot", "sim", timeout=60)
    assert r.returncode == 2 and "cannot open" in r.stderr


def test_telemetry_settings_parse() -> None:
    assert TelemetrySettings.parse("save:/tmp/x.rrd").path == Path("/tmp/x.rrd")


def _sigterm_after_the_viewer_went_away(tmp_path: Path) -> tuple[int, str, float]:
    """civil-run's exit status, output and how long it took to exit after SIGTERM (0 where
    it had ended on its own before the signal)."""
    pid_file = fake_viewer(tmp_path, listens=True)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}", "DISPLAY": ":77"}
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "civil.runtime.cli", "--robot", "sim"),
            *("--episodes", "5", "--rerun", "spawn", "-v"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "episode 0:" in line:
                break
        stop_fake_viewer(pid_file)
        time.sleep(2.0)  # the run goes on into the next episode without its viewer
        if proc.poll() is not None:  # ended on its own (a safety stop): the caller sees why
            return proc.returncode, proc.communicate()[0], 0.0
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stop_fake_viewer(pid_file)
    return proc.returncode, rest, elapsed


def test_sigterm_ends_a_run_whose_viewer_went_away_within_a_second(tmp_path: Path) -> None:
    """``--rerun spawn``, the viewer (Rerun's gRPC server, no window) killed after the first
    episode: the run goes on, and SIGTERM ends it, arm stopped, within a second."""
    for _ in range(3):  # a run a deadline stop ended first (see above) is run again
        code, rest, elapsed = _sigterm_after_the_viewer_went_away(tmp_path)
        if not stopped_by_a_deadline(rest) or "stopped by signal" in rest:
            break
    assert code == 1 and "stopped by signal" in rest, rest[-2000:]
    assert elapsed < 1.0, (elapsed, rest[-2000:])
