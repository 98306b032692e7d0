"""The driver's side of the wire protocol (docs/protocol.md), shared by civil-sim and
civil-franka.

``DriverEndpoint`` listens on a Zenoh session and does what every driver does the same way:
JOINT_STATE and DRIVER_STATUS with their sequence numbers; the command stream (the newest
command in sequence order, what is left of its ttl, and the counts of commands missed,
superseded and malformed, with their latency); the reset queryable (a request that does not
decode gets its error reply here, the driver answers the others); the info queryable; the
liveliness token. ``Pacer`` keeps a control loop's period and counts its lateness;
``add_driver_arguments`` and ``serve`` are the command line every driver shares.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zenoh

from civil.runtime.protocol import (
    DriverMode,
    DriverStatus,
    JointState,
    JointVelocityCommand,
    Keys,
    ProtocolError,
    ResetReply,
    ResetRequest,
    RobotInfo,
)
from civil.runtime.transport import (
    DEFAULT_ENDPOINT,
    Latest,
    ZenohSettings,
    open_listening_session,
)

MAX_SAMPLES = 1_000_000  # latency and lateness samples a driver keeps (a day at 10 Hz)
FAR_BEHIND_S = 0.25  # a loop this late (debugger, suspended) starts again, not catching up


class EndpointStats(Protocol):
    """The counters a driver's statistics hold for its endpoint and its loop."""

    states_published: int
    commands_received: int
    commands_malformed: int
    # Commands that never arrived, from the seq jumps between consecutive arrivals of one
    # sender (a seq that goes back is a restarted sender: counting starts again).
    commands_missed: int
    # Commands that arrived and were never acted on: a newer one came before the driver's
    # loop read it.
    commands_superseded: int
    command_latency_s: list[float]
    overruns: int
    tick_lateness_s: list[float]


def stats_summary(stats: EndpointStats) -> dict[str, float | int]:
    """A driver's counters, with the median, p95, p99 and maximum (ms) of its tick
    lateness and command latency. Latency is receipt minus the command's send time, both
    Unix time: meaningful only where sender and driver share a clock (one computer)."""
    out: dict[str, float | int] = {k: v for k, v in vars(stats).items() if not isinstance(v, list)}
    for name, values in (
        ("tick_late_ms", stats.tick_lateness_s),
        ("command_latency_ms", stats.command_latency_s),
    ):
        if values:
            a = np.asarray(values) * 1e3
            for q in (50, 95, 99):
                out[f"{name}_p{q}"] = float(np.percentile(a, q))
            out[f"{name}_max"] = float(a.max())
    return out


class DriverEndpoint:
    """A driver's publishers, command subscriber and queryables on one listening session.

    ``on_reset`` answers each reset request that decoded (on Zenoh's thread; it may block
    until the driver's loop has done it); ``episode`` is the episode a reply to one that
    did not decode names.
    """

    def __init__(
        self,
        settings: ZenohSettings,
        keys: Keys,
        info: RobotInfo,
        stats: EndpointStats,
        on_reset: Callable[[ResetRequest], ResetReply],
        episode: Callable[[], int],
    ) -> None:
        self.keys = keys
        self.stats = stats
        self._on_reset_request = on_reset
        self._episode = episode
        self._state_seq = 0
        self._status_seq = 0
        self._cmd: JointVelocityCommand | None = None
        self._cmd_received = 0.0
        self._last_cmd_seq = -1
        self._arrived_seq = -1  # the seq of the newest command that arrived (Zenoh's thread)
        self._taken = 0  # commands received when the loop last took one
        self.session = open_listening_session(settings)
        self._state_pub = self.session.declare_publisher(
            keys.state, congestion_control=zenoh.CongestionControl.DROP
        )
        self._status_pub = self.session.declare_publisher(keys.status)
        self._commands = Latest(
            self.session, keys.command, JointVelocityCommand.decode, on_message=self._arrived
        )
        self._reset_q = self.session.declare_queryable(keys.reset, self._on_reset)
        reply = info.encode()
        self._info_q = self.session.declare_queryable(
            keys.info, lambda query: query.reply(query.key_expr, reply)
        )
        self._alive = self.session.liveliness().declare_token(keys.alive)

    # ------------------------------------------------------------ publishing

    def publish_state(self, t: float, q: np.ndarray, dq: np.ndarray, width: float) -> None:
        self._state_seq += 1
        msg = JointState(seq=self._state_seq, time=t, q=q, dq=dq, gripper_width=width)
        self._state_pub.put(msg.encode())
        self.stats.states_published += 1

    def publish_status(
        self,
        t: float,
        mode: DriverMode,
        tripped: bool,
        episode: int,
        last_error: str,
        success: bool = False,
    ) -> None:
        self._status_seq += 1
        msg = DriverStatus(
            seq=self._status_seq,
            time=t,
            mode=mode,
            watchdog_tripped=tripped,
            success=success,
            episode=episode,
            last_error=last_error,
        )
        self._status_pub.put(msg.encode())

    # ------------------------------------------------------------ commands

    def command(self, now: float) -> tuple[JointVelocityCommand | None, float]:
        """The command to follow at ``now`` (monotonic) and what is left of its ttl (s;
        negative once it ran out, or without any command since the last reset).

        A newer command replaces it; one that arrives out of order is ignored, unless the
        stream had gone stale (a restarted sender). The ttl is the protocol's clamp of the
        command's own, so one command with a huge ttl and then silence cannot keep the
        arm moving.
        """
        cmd, received = self._commands.get()
        if cmd is not None and received > self._cmd_received:
            stale = self._cmd is None or now - self._cmd_received > self._cmd.effective_ttl
            if cmd.seq > self._last_cmd_seq or stale:
                self._cmd, self._cmd_received, self._last_cmd_seq = cmd, received, cmd.seq
            arrived = self._commands.counter.received
            self.stats.commands_superseded += max(0, arrived - self._taken - 1)
            self._taken = arrived
        if self._cmd is None:
            return None, -1.0
        return self._cmd, self._cmd.effective_ttl - (now - self._cmd_received)

    def forget_commands(self) -> None:
        """After a reset: commands received before it belong to the last episode, and one
        still waiting would set the gripper the reset just set."""
        self._cmd = None
        self._cmd_received = time.monotonic()
        self._last_cmd_seq = -1
        self._taken = self._commands.counter.received

    def _arrived(self, cmd: JointVelocityCommand) -> None:
        if self._arrived_seq >= 0 and cmd.seq > self._arrived_seq + 1:
            self.stats.commands_missed += cmd.seq - self._arrived_seq - 1
        self._arrived_seq = cmd.seq
        if len(self.stats.command_latency_s) < MAX_SAMPLES:
            self.stats.command_latency_s.append(time.time() - cmd.time)

    # ------------------------------------------------------------ resets

    def _on_reset(self, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        try:
            request = ResetRequest.decode(raw)
        except ProtocolError as exc:  # every bad request gets its error reply
            reply = ResetReply(seq=0, ok=False, episode=self._episode(), message=str(exc))
        else:
            reply = self._on_reset_request(request)
        query.reply(query.key_expr, reply.encode())

    # ------------------------------------------------------------ closing

    def close(self) -> None:
        """Leave Zenoh: the token, the queryables, the subscriber, then the session; the
        command counters go into the statistics."""
        counter = self._commands.counter
        self.stats.commands_received = counter.received
        self.stats.commands_malformed = counter.dropped
        for closer in (
            self._alive.undeclare,
            self._info_q.undeclare,
            self._reset_q.undeclare,
            self._commands.close,
        ):
            with contextlib.suppress(zenoh.ZError):
                closer()
        self.session.close()


class Pacer:
    """A control loop's period: :meth:`wait` sleeps until the next tick is due, records how
    late each tick ended, and counts the ticks more than a period late."""

    def __init__(self, period_s: float, stats: EndpointStats) -> None:
        self.period_s = period_s
        self.stats = stats
        self._next = time.perf_counter()

    def wait(self) -> None:
        self._next += self.period_s
        delay = self._next - time.perf_counter()
        if len(self.stats.tick_lateness_s) < MAX_SAMPLES:
            self.stats.tick_lateness_s.append(max(0.0, -delay))
        if delay > 0:
            time.sleep(delay)
        elif delay < -self.period_s:
            self.stats.overruns += 1
            if delay < -FAR_BEHIND_S:
                self._next = time.perf_counter()


# ---------------------------------------------------------------- the command line


class Driver(Protocol):
    def stop(self) -> None: ...
    def run(self, duration_s: float | None = None) -> Any: ...  # statistics with summary()
    def close(self) -> None: ...


def add_driver_arguments(p: argparse.ArgumentParser) -> None:
    """The options every driver has: where it listens, how long it runs, its statistics
    at exit, and how much it logs."""
    p.add_argument(
        "--zenoh-endpoint", default=DEFAULT_ENDPOINT, help="where to listen (default %(default)s)"
    )
    p.add_argument(
        "--zenoh-config", type=Path, help="a Zenoh JSON5 config file, used instead of the defaults"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds of wall time")
    p.add_argument(
        "--json", action="store_true", help="print run statistics as one JSON line at exit"
    )
    p.add_argument("-v", "--verbose", action="store_true")


def driver_logging(args: argparse.Namespace) -> None:
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


def zenoh_settings(args: argparse.Namespace) -> ZenohSettings:
    return ZenohSettings(endpoint=args.zenoh_endpoint, config_file=args.zenoh_config)


def serve(driver: Driver, args: argparse.Namespace) -> int:
    """Run ``driver`` until SIGINT, SIGTERM or ``--duration``, close it, and with ``--json``
    print its statistics; the exit status."""

    def _stop(_signum: int, _frame: object) -> None:
        driver.stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        stats = driver.run(args.duration)
    finally:
        driver.close()
    if args.json:
        print(json.dumps(stats.summary()), flush=True)
    return 0
