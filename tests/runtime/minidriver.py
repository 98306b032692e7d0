"""A small driver written from docs/protocol.md, for the tests of what the runtime does with
what a driver says: real Zenoh on loopback, no simulator. Its arm is a kinematic one (the
joint positions integrate the commanded velocities), its cameras show flat grey, and the
tests set what it reports (a mode, an error, a joint pushed past its limit, a reset reply).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from civil.runtime.limits import FRANKA, robot_info_from_limits
from civil.runtime.protocol import (
    MAX_TTL_S,
    CameraFrame,
    DriverMode,
    DriverStatus,
    Encoding,
    JointState,
    JointVelocityCommand,
    Keys,
    ResetReply,
    ResetRequest,
    RobotInfo,
)
from civil.runtime.transport import ZenohSettings, free_endpoint, open_listening_session

HOME_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


@dataclass
class Received:
    command: JointVelocityCommand
    at: float  # local monotonic receipt time, s


class MiniDriver:
    """Publishes states at 100 Hz, frames at 10 Hz and its status at 10 Hz and on change;
    answers resets with ``reply(request)`` (default: ok, ``"loaded"``) and ``civil/<robot>/
    info`` with ``info`` (default: the Panda's limits; None: no info queryable)."""

    def __init__(
        self,
        robot: str,
        reply: Callable[[ResetRequest, int], ResetReply] | None = None,
        cameras: tuple[str, ...] = ("static", "ego"),
        info: RobotInfo | str | None = "panda",
    ) -> None:
        self.keys = Keys(robot)
        self.settings = ZenohSettings(endpoint=free_endpoint(), connect_timeout_s=20.0)
        self.session = open_listening_session(self.settings)
        self.received: list[Received] = []
        self.q = HOME_Q.copy()
        self.dq = np.zeros(7)
        self.mode = DriverMode.IDLE
        self.last_error = ""
        self.episode = 0
        self._reply = reply
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._state_pub = self.session.declare_publisher(
            self.keys.state, congestion_control=zenoh.CongestionControl.DROP
        )
        self._status_pub = self.session.declare_publisher(self.keys.status)
        self._frame_pubs = {c: self.session.declare_publisher(self.keys.camera(c)) for c in cameras}
        self._cmd_sub = self.session.declare_subscriber(self.keys.command, self._on_command)
        self._reset_q = self.session.declare_queryable(self.keys.reset, self._on_reset)
        if info == "panda":
            info = robot_info_from_limits("panda", FRANKA)
        self._info = None if info is None else info.encode()
        self._info_q = (
            None
            if self._info is None
            else self.session.declare_queryable(self.keys.info, self._on_info)
        )
        self._token = self.session.liveliness().declare_token(self.keys.alive)
        self._seq = {"state": 0, "status": 0, "frame": 0}
        self._threads = [
            threading.Thread(target=self._states, daemon=True),
            threading.Thread(target=self._frames, daemon=True),
        ]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------ what tests set

    def set_mode(self, mode: DriverMode, error: str = "") -> None:
        with self._lock:
            self.mode, self.last_error = mode, error
        self._publish_status()

    def push_joint(self, joint: int, to: float) -> None:
        """Report joint ``joint`` (0-based) at ``to`` rad from now on, as contact might."""
        with self._lock:
            self.q[joint] = to

    def commands(self) -> list[Received]:
        with self._lock:
            return list(self.received)

    # ------------------------------------------------------------ Zenoh threads

    def _on_command(self, sample: zenoh.Sample) -> None:
        try:
            cmd = JointVelocityCommand.decode(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.received.append(Received(cmd, time.monotonic()))
            if self.mode is DriverMode.IDLE:
                self.mode = DriverMode.RUNNING

    def _on_info(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, self._info)

    def _on_reset(self, query: zenoh.Query) -> None:
        request = ResetRequest.decode(query.payload.to_bytes())
        with self._lock:
            self.episode += 1
            self.q = HOME_Q.copy()
            self.dq = np.zeros(7)
            self.received.clear()
            if self.mode is not DriverMode.FAULT:
                self.mode = DriverMode.IDLE
        self._publish_status()
        reply = (
            self._reply(request, self.episode)
            if self._reply is not None
            else ResetReply(seq=request.seq, ok=True, episode=self.episode, message="loaded")
        )
        query.reply(query.key_expr, reply.encode())

    # ------------------------------------------------------------ publishing threads

    def _publish_status(self) -> None:
        with self._lock:
            self._seq["status"] += 1
            msg = DriverStatus(
                seq=self._seq["status"],
                time=time.monotonic(),
                mode=self.mode,
                watchdog_tripped=False,
                success=False,
                episode=self.episode,
                last_error=self.last_error,
            )
        self._status_pub.put(msg.encode())

    def _states(self) -> None:
        dt = 0.01
        n = 0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                last = self.received[-1] if self.received else None
                fresh = last is not None and now - last.at <= min(last.command.ttl, MAX_TTL_S)
                self.dq = last.command.dq.copy() if fresh else np.zeros(7)
                self.q = self.q + self.dq * dt
                self._seq["state"] += 1
                msg = JointState(
                    seq=self._seq["state"], time=now, q=self.q, dq=self.dq, gripper_width=0.08
                )
            self._state_pub.put(msg.encode())
            n += 1
            if n % 10 == 0:
                self._publish_status()
            self._stop.wait(dt)

    def _frames(self) -> None:
        images = {
            "static": np.full((200, 200, 3), 90, np.uint8),
            "ego": np.full((84, 84, 3), 60, np.uint8),
        }
        while not self._stop.is_set():
            self._seq["frame"] += 1
            for name, pub in self._frame_pubs.items():
                frame = CameraFrame(
                    seq=self._seq["frame"],
                    capture_time=time.monotonic(),
                    camera=name,
                    encoding=Encoding.RGB8,
                    pixels=images.get(name, images["ego"]),
                )
                pub.put(frame.encode())
            self._stop.wait(0.1)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self._token.undeclare()
        self.session.close()
