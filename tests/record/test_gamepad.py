"""The gamepad teleop: its mapping from a pad's sticks, triggers and buttons to the grasp
point's twist, the gripper and the episode keys; and SDL (pygame, dummy video driver) on
this machine, which has no pad, refusing the device in one line."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from civil.record.gamepad import DEADZONE, GamepadMapping
from civil.record.teleop import ANGULAR_SPEED, LINEAR_SPEED, Key, TeleopError

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # as civil.record.gamepad does
pytest.importorskip("pygame", reason="pygame is not installed (civil[record])")


def test_the_sticks_and_triggers_move_the_grasp_point_in_the_base_frame() -> None:
    m = GamepadMapping()
    forward_left = m.input({"lefty": -1.0, "leftx": -1.0}, set())
    np.testing.assert_allclose(forward_left.twist, [LINEAR_SPEED, LINEAR_SPEED, 0, 0, 0, 0])
    up = m.input({"triggerright": 1.0, "triggerleft": 0.0}, set())
    np.testing.assert_allclose(up.twist, [0, 0, LINEAR_SPEED, 0, 0, 0])
    down = m.input({"triggerleft": 1.0}, set())
    np.testing.assert_allclose(down.twist, [0, 0, -LINEAR_SPEED, 0, 0, 0])
    turn = m.input({"rightx": 1.0}, set())  # right: clockwise seen from above
    np.testing.assert_allclose(turn.twist, [0, 0, 0, 0, 0, -ANGULAR_SPEED])


def test_a_stick_inside_its_dead_zone_holds_the_arm_and_travel_scales_to_full_speed() -> None:
    m = GamepadMapping()
    assert not m.input({"lefty": -DEADZONE, "rightx": 0.9 * DEADZONE}, set()).twist.any()
    half = m.input({"lefty": -(DEADZONE + (1 - DEADZONE) / 2)}, set()).twist[0]
    assert half == pytest.approx(LINEAR_SPEED / 2)
    assert m.input({"lefty": -1.5}, set()).twist[0] == pytest.approx(LINEAR_SPEED)


def test_the_gripper_and_the_keys_act_once_per_press_not_while_held() -> None:
    m = GamepadMapping()
    first = m.input({}, {"a", "start"})
    assert first.gripper == 1.0 and first.keys == (Key.START,)
    held = m.input({}, {"a", "start"})
    assert held.gripper == 1.0 and held.keys == ()
    m.input({}, set())
    again = m.input({}, {"a", "y"})
    assert again.gripper == 0.0 and again.keys == (Key.SAVE,)
    both = m.input({}, {"x", "b", "back"})
    assert set(both.keys) == {Key.DISCARD, Key.REDO, Key.QUIT}


def test_no_pad_plugged_in_is_refused_in_one_line() -> None:
    from civil.record.gamepad import GamepadTeleop

    with pytest.raises(TeleopError, match="0 game controller"):
        GamepadTeleop()
    r = subprocess.run(
        [*(sys.executable, "-m", "civil.record.cli", "--robot", "sim", "--task", "pick"),
         *("--out", "/nonexistent/never.hdf5", "--teleop", "gamepad:1")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "game controller(s) found" in r.stderr, r.stderr
    assert r.stderr.strip().count("\n") == 0, r.stderr
    r = subprocess.run(
        [*(sys.executable, "-m", "civil.record.cli", "--robot", "sim", "--task", "pick"),
         *("--out", "/nonexistent/never.hdf5", "--teleop", "gamepad:x")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert r.returncode == 2 and "the pad's number" in r.stderr, r.stderr
