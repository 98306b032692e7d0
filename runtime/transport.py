"""Zenoh sessions and typed subscribers over the wire protocol.

Defaults keep everything on this computer: the driver is a Zenoh peer that listens on
127.0.0.1 only, everyone else is a client that connects to it, and multicast scouting is
off (Zenoh's own default listens on every interface and scouts the LAN). A standard Zenoh
JSON5 config file replaces all of this for routers across hosts, TLS and access control.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

import zenoh

from civil.runtime.protocol import DecodeCounter, ProtocolError

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

T = TypeVar("T")


class TransportError(RuntimeError):
    """A Zenoh session could not be opened or configured."""


@dataclass(frozen=True)
class ZenohSettings:
    """How to reach the other side.

    ``endpoint`` is where the driver listens and where clients connect. ``config_file``,
    when given, is a standard Zenoh JSON5 config used instead of everything else.
    """

    endpoint: str = DEFAULT_ENDPOINT
    config_file: Path | None = None
    connect_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if "/" not in self.endpoint:
            raise ValueError(
                f"ZenohSettings.endpoint must look like tcp/127.0.0.1:7447, got {self.endpoint!r}"
            )
        if self.connect_timeout_s <= 0:
            raise ValueError(
                f"ZenohSettings.connect_timeout_s must be positive, got {self.connect_timeout_s}"
            )


def _config(settings: ZenohSettings, *, listen: bool) -> zenoh.Config:
    if settings.config_file is not None:
        path = Path(settings.config_file)
        if not path.is_file():
            raise TransportError(f"Zenoh config file not found: {path}")
        try:
            return zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise TransportError(f"invalid Zenoh config {path}: {exc}") from None
    conf = zenoh.Config()
    if listen:
        conf.insert_json5("mode", json.dumps("peer"))
        conf.insert_json5("listen/endpoints", json.dumps([settings.endpoint]))
        conf.insert_json5("connect/endpoints", json.dumps([]))
    else:
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([settings.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_listening_session(settings: ZenohSettings) -> zenoh.Session:
    """Open the driver's session: a peer listening on ``settings.endpoint``."""
    try:
        return zenoh.open(_config(settings, listen=True))
    except zenoh.ZError as exc:
        raise TransportError(f"cannot listen on {settings.endpoint}: {_first_line(exc)}") from None


def open_client_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a client session to the driver, retrying until ``connect_timeout_s``."""
    conf_error: TransportError | None = None
    deadline = time.monotonic() + settings.connect_timeout_s
    while True:
        try:
            return zenoh.open(_config(settings, listen=False))
        except zenoh.ZError as exc:
            conf_error = TransportError(
                f"cannot connect to {settings.endpoint}: {_first_line(exc)}"
            )
        if time.monotonic() >= deadline:
            raise conf_error
        time.sleep(0.1)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port that is free right now (for a driver we start ourselves)."""
    import socket  # noqa: PLC0415

    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    return line.split("  at ")[0]


class Latest(Generic[T]):
    """Subscribes to one key expression, decodes each sample, keeps the newest message.

    Malformed samples are counted and dropped; the subscriber keeps going. ``on_message``
    (optional) runs on Zenoh's thread for every good message and must be quick.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        decode: Callable[[bytes], T],
        on_message: Callable[[T], None] | None = None,
    ) -> None:
        self._decode = decode
        self._on_message = on_message
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._latest: T | None = None
        self._received_at = 0.0
        self.counter = DecodeCounter()
        self._sub = session.declare_subscriber(key, self._handle)

    def _handle(self, sample: zenoh.Sample) -> None:
        try:
            msg = self._decode(sample.payload.to_bytes())
        except ProtocolError as exc:
            with self._lock:
                self.counter.dropped += 1
                self.counter.last_error = str(exc)
            log.debug("dropped malformed sample on %s: %s", sample.key_expr, exc)
            return
        with self._cond:
            self._latest = msg
            self._received_at = time.monotonic()
            self.counter.received += 1
            self._cond.notify_all()
        if self._on_message is not None:
            self._on_message(msg)

    def get(self) -> tuple[T | None, float]:
        """The newest message and the local monotonic time it arrived (0.0 if none)."""
        with self._lock:
            return self._latest, self._received_at

    def wait(self, timeout: float, newer_than: int = 0) -> T | None:
        """Block until at least ``newer_than + 1`` messages were received, or time out."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.counter.received <= newer_than:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            return self._latest

    def wait_newer(self, after: float, timeout: float) -> T | None:
        """The newest message once one arrived after local monotonic time ``after``,
        waiting up to ``timeout`` s (None if none did)."""
        with self._cond:
            self._cond.wait_for(
                lambda: self._latest is not None and self._received_at > after, timeout
            )
            return self._latest if self._latest is not None and self._received_at > after else None

    def close(self) -> None:
        self._sub.undeclare()
