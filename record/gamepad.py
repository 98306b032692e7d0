"""A gamepad as the teleop device (``civil-record --teleop gamepad[:N]``), through SDL's game
controller support in pygame: any pad SDL has a mapping for (Xbox, PlayStation, Switch
and most others) gives the same layout, on a machine without a display (SDL's dummy
video driver; joystick events also arrive without a focused window).

The layout, robot base frame (x away from the base, y left, z up):

- left stick: the grasp point in the table's plane (forward is +x, left is +y);
- right trigger up, left trigger down (z);
- right stick left / right: the hand turns about z;
- A: closes or opens the gripper;
- Start: start an episode, Y: save, X: discard, B: redo, Back: quit.

Stick travel inside ``DEADZONE`` reads as zero, the rest scales to the full speed. A pad
that is unplugged ends the device: ``poll`` returns None, and the recorder's controller
ramps the arm to rest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from civil.record.teleop import ANGULAR_SPEED, LINEAR_SPEED, Key, TeleopError, TeleopInput

DEADZONE = 0.15  # of a stick's or trigger's travel
AXIS_MAX = 32767.0  # SDL's axis range: sticks -32768..32767, triggers 0..32767

# button -> episode key (SDL's standard game controller names)
BUTTON_KEYS = {"start": Key.START, "y": Key.SAVE, "x": Key.DISCARD, "b": Key.REDO}
BUTTON_KEYS |= {"back": Key.QUIT}
GRIPPER_BUTTON = "a"
AXES = ("leftx", "lefty", "rightx", "righty", "triggerleft", "triggerright")


def _dead(v: float) -> float:
    """A stick or trigger reading (-1..1) with the dead zone taken out, rescaled to -1..1."""
    if abs(v) <= DEADZONE:
        return 0.0
    return float(np.sign(v) * min((abs(v) - DEADZONE) / (1.0 - DEADZONE), 1.0))


@dataclass
class GamepadMapping:
    """The pad's state (axes -1..1, triggers 0..1; buttons held) -> the teleop's input:
    the gripper toggles and the keys fire once per press, not while a button is held."""

    gripper: float = 0.0
    _held: set[str] = field(default_factory=set)

    def input(self, axes: dict[str, float], buttons: set[str]) -> TeleopInput:
        pressed = buttons - self._held
        self._held = set(buttons)
        if GRIPPER_BUTTON in pressed:
            self.gripper = 0.0 if self.gripper else 1.0
        twist = np.zeros(6)
        twist[0] = -_dead(axes.get("lefty", 0.0)) * LINEAR_SPEED  # SDL: down is +
        twist[1] = -_dead(axes.get("leftx", 0.0)) * LINEAR_SPEED  # SDL: right is +
        up = _dead(axes.get("triggerright", 0.0)) - _dead(axes.get("triggerleft", 0.0))
        twist[2] = up * LINEAR_SPEED
        twist[5] = -_dead(axes.get("rightx", 0.0)) * ANGULAR_SPEED  # right turns clockwise
        keys = tuple(key for name, key in BUTTON_KEYS.items() if name in pressed)
        return TeleopInput(twist, self.gripper, keys)


def _pygame() -> Any:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # no window, no display needed
    os.environ.setdefault("SDL_JOYSTICK_ALLOW_BACKGROUND_EVENTS", "1")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame  # noqa: PLC0415
        from pygame._sdl2 import controller  # noqa: PLC0415
    except ImportError:
        raise TeleopError("--teleop gamepad needs pygame (pip install 'civil[record]')") from None
    return pygame, controller


class GamepadTeleop:
    """The ``index``-th game controller SDL finds (0: the first)."""

    def __init__(self, index: int = 0) -> None:
        pygame, controller = _pygame()
        self._pygame, self._controller = pygame, controller
        pygame.display.init()
        controller.init()
        found = [i for i in range(controller.get_count()) if controller.is_controller(i)]
        if index >= len(found):
            joysticks = controller.get_count()
            self._quit()
            raise TeleopError(
                f"--teleop gamepad{f':{index}' if index else ''}: {len(found)} game "
                f"controller(s) found ({joysticks} joystick(s) in all): is the pad plugged in?"
            )
        self.pad = controller.Controller(found[index])
        self.name = self.pad.name
        self._mapping = GamepadMapping()
        self._finished = False

    @property
    def finished(self) -> bool:
        return self._finished

    def poll(self, now: float) -> TeleopInput | None:
        pg = self._pygame
        for event in pg.event.get():
            if event.type == pg.CONTROLLERDEVICEREMOVED:
                self._finished = True
        if self._finished or not self.pad.attached():
            self._finished = True
            return None
        axes = {
            name: self.pad.get_axis(getattr(pg, f"CONTROLLER_AXIS_{name.upper()}")) / AXIS_MAX
            for name in AXES
        }
        buttons = {
            name
            for name in (GRIPPER_BUTTON, *BUTTON_KEYS)
            if self.pad.get_button(getattr(pg, f"CONTROLLER_BUTTON_{name.upper()}"))
        }
        return self._mapping.input(axes, buttons)

    def _quit(self) -> None:
        self._controller.quit()
        self._pygame.display.quit()

    def close(self) -> None:
        self.pad.quit()
        self._quit()
