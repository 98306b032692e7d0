"""Teleoperation devices: each gives, once per control step, a twist of the grasp point,
a gripper command and the episode keys pressed since the last step.

- :class:`KeyboardTeleop`: keys in a terminal (no display): the terminal is put in
  cbreak mode (unbuffered, no echo; Ctrl-C still interrupts). A terminal sends no key
  releases, so a motion key moves the arm for ``HOLD_S`` after its last press; the
  terminal's auto-repeat keeps a held key moving.
- :class:`ScriptTeleop`: JSON lines with times, for tests and for scripted "human-style"
  demonstrations (see its docstring).

``poll`` returns None when the device sent nothing: the recorder then sends no target,
and the controller ramps the arm to rest (a teleop that stops sending stops the arm).
Gamepads: ``civil.record.gamepad`` (pygame's SDL game controllers).
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import select
import sys
import termios
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

LINEAR_SPEED = 0.08  # m/s of the grasp point while a motion key is held
ANGULAR_SPEED = 0.4  # rad/s about the base's z axis
HOLD_S = 0.5  # s a motion key keeps moving after its last press (> the terminal's repeat delay)


class TeleopError(ValueError):
    """A teleoperation device or script that cannot be used."""


class Key(enum.Enum):
    """What a person asks of the recorder."""

    START = "start"  # reset the robot to the next scenario and record
    SAVE = "save"  # stop the arm, write the episode
    DISCARD = "discard"  # stop the arm, drop the episode
    REDO = "redo"  # drop the episode and record the same scenario again
    QUIT = "quit"  # end the session (an episode not saved is dropped)
    # A scripted session's end of an episode (no key of a keyboard or pad): saved where the
    # simulator says it succeeded, dropped where not; the next start takes the next scenario.
    KEEP = "keep"


@dataclass(frozen=True)
class TeleopInput:
    twist: np.ndarray  # (6,): grasp point m/s, then hand rad/s, robot base frame
    gripper: float  # 0 open, 1 closed
    keys: tuple[Key, ...] = ()


class Teleop(Protocol):
    def poll(self, now: float) -> TeleopInput | None:
        """The device's input at ``now`` (s on the recorder's control clock), or None
        if it sent nothing."""
        ...

    @property
    def finished(self) -> bool:
        """Nothing more will come (a script ended, the terminal closed)."""
        ...

    def close(self) -> None: ...


# ---------------------------------------------------------------- keyboard

# key -> (twist index, sign); x forward (away from the base), y left, z up.
MOTION_KEYS = {
    "i": (0, 1.0),
    "k": (0, -1.0),
    "j": (1, 1.0),
    "l": (1, -1.0),
    "u": (2, 1.0),
    "o": (2, -1.0),
    "n": (5, 1.0),
    "m": (5, -1.0),
}
EPISODE_KEYS = {"\r": Key.START, "\n": Key.START, "s": Key.SAVE, "d": Key.DISCARD}
EPISODE_KEYS |= {"r": Key.REDO, "q": Key.QUIT}
HELP = (
    "keys: Enter start | s save | d discard | r redo | q quit || "
    "i/k forward/back, j/l left/right, u/o up/down, n/m turn, g gripper, space stop"
)


class KeyboardTeleop:
    """Keys from a terminal file descriptor (stdin by default)."""

    def __init__(self, fd: int | None = None) -> None:
        self.fd = os.dup(0) if fd is None else fd
        if not os.isatty(self.fd):
            raise TeleopError("--teleop keyboard needs a terminal on stdin")
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        self._pressed: dict[int, tuple[float, float]] = {}  # twist index -> (sign, last press)
        self._gripper = 0.0
        self._finished = False

    @property
    def finished(self) -> bool:
        return self._finished

    def poll(self, now: float) -> TeleopInput | None:
        keys: list[Key] = []
        for ch in self._read():
            if ch in MOTION_KEYS:
                index, sign = MOTION_KEYS[ch]
                self._pressed[index] = (sign, now)
            elif ch == " ":
                self._pressed.clear()
            elif ch == "g":
                self._gripper = 0.0 if self._gripper else 1.0
            elif ch in EPISODE_KEYS:
                keys.append(EPISODE_KEYS[ch])
        if self._finished:
            return None
        twist = np.zeros(6)
        for index, (sign, at) in list(self._pressed.items()):
            if now - at > HOLD_S:
                del self._pressed[index]
                continue
            twist[index] = sign * (LINEAR_SPEED if index < 3 else ANGULAR_SPEED)
        return TeleopInput(twist, self._gripper, tuple(keys))

    def _read(self) -> str:
        out = ""
        while not self._finished and select.select([self.fd], [], [], 0)[0]:
            try:
                chunk = os.read(self.fd, 64)
            except OSError:
                chunk = b""
            if not chunk:  # the terminal closed
                self._finished = True
                break
            out += chunk.decode(errors="ignore")
        return out

    def read_line(self, question: str, say: Callable[[str], None]) -> str:
        """The answer to ``question`` (shown with ``say``), one line typed on the terminal
        (``--prompt ask``), without its newline. While it is typed the terminal is back in
        its own mode (echo, line editing), so the keys are the line's, not the arm's; keys
        typed before the question are dropped and motion keys held before are released.
        :class:`TeleopError` if the terminal closed."""
        self._pressed.clear()
        termios.tcflush(self.fd, termios.TCIFLUSH)
        termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        say(question)
        line = b""
        try:
            while b"\n" not in line:
                try:
                    chunk = os.read(self.fd, 1024)
                except OSError:
                    chunk = b""
                if not chunk:
                    self._finished = True
                    raise TeleopError("the terminal closed while a prompt was asked for")
                line += chunk
        finally:
            with contextlib.suppress(termios.error):
                tty.setcbreak(self.fd)
        return line.split(b"\n")[0].decode(errors="replace").strip("\r")

    def close(self) -> None:
        with contextlib.suppress(termios.error):
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        os.close(self.fd)


def read_stdin_line(question: str, say: Callable[[str], None]) -> str:
    """The answer to ``question`` (shown with ``say``): one line from stdin (``--prompt
    ask`` with a device other than the keyboard), without its newline; :class:`TeleopError`
    at the end of the input."""
    say(question)
    line = sys.stdin.readline()
    if not line:
        raise TeleopError("the input closed while a prompt was asked for (--prompt ask)")
    return line.rstrip("\r\n")


# ---------------------------------------------------------------- script


@dataclass(frozen=True)
class ScriptEvent:
    t: float  # s on the recorder's control clock (it stands still while the robot resets)
    twist: np.ndarray | None = None
    gripper: float | None = None
    key: Key | None = None
    silent: bool = False


@dataclass
class ScriptTeleop:
    """A scripted device: JSON lines, each with a time ``t`` (s) and one of

    - ``"twist": [vx, vy, vz, wx, wy, wz]`` (m/s, rad/s, robot base frame) with an
      optional ``"gripper": 0 | 1``: held until the next twist or silence;
    - ``"key": "start" | "save" | "discard" | "redo" | "quit" | "keep"`` (``keep``: saved
      if the simulator says the episode succeeded, dropped if not, the next start taking
      the next scenario either way: what ``civil.record.script_expert`` ends episodes with);
    - ``"silent": true``: the device stops sending (until the next twist).

    Times run on the recorder's control clock (seconds of control steps), which stands
    still while the robot resets or an episode is written, so a script plays the same
    however long those take. A start key ends what the last episode held: the device is
    silent, the gripper open, until the next twist. After its last line the device is
    finished (silent for good)."""

    events: list[ScriptEvent]
    _next: int = 0
    _twist: np.ndarray | None = field(default=None)
    _gripper: float = 0.0

    @classmethod
    def from_file(cls, path: Path) -> ScriptTeleop:
        try:
            lines = Path(path).read_text().splitlines()
        except OSError as exc:
            raise TeleopError(f"{path}: {exc.strerror or exc}") from None
        return cls(list(_parse(lines, str(path))))

    @property
    def finished(self) -> bool:
        return self._next >= len(self.events)

    def poll(self, now: float) -> TeleopInput | None:
        keys: list[Key] = []
        while self._next < len(self.events) and self.events[self._next].t <= now + 1e-9:
            ev = self.events[self._next]
            self._next += 1
            if ev.key is not None:
                keys.append(ev.key)
            if ev.key is Key.START:  # a new episode holds nothing of the last one
                self._twist, self._gripper = None, 0.0
            if ev.silent:
                self._twist = None
            if ev.twist is not None:
                self._twist = ev.twist
            if ev.gripper is not None:
                self._gripper = ev.gripper
        if self._twist is None or self.finished:
            return TeleopInput(np.zeros(6), self._gripper, tuple(keys)) if keys else None
        return TeleopInput(self._twist, self._gripper, tuple(keys))

    def close(self) -> None:
        pass


def _parse(lines: list[str], where: str) -> Iterator[ScriptEvent]:
    last = -np.inf
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            doc = json.loads(line)
            t = float(doc["t"])
            if not np.isfinite(t) or t < last:
                raise ValueError(f"times must be finite and not decrease, got {t}")
            last = t
            twist = doc.get("twist")
            if twist is not None:
                twist = np.asarray(twist, dtype=float)
                if twist.shape != (6,) or not np.all(np.isfinite(twist)):
                    raise ValueError("twist must be 6 finite numbers")
            gripper = doc.get("gripper")
            if gripper is not None and gripper not in (0, 1):
                raise ValueError(f"gripper must be 0 or 1, got {gripper!r}")
            key = Key(doc["key"]) if "key" in doc else None
            yield ScriptEvent(t, twist, gripper, key, bool(doc.get("silent", False)))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            raise TeleopError(f"{where}:{n}: {exc}") from None
