"""The causal encoders run as frames arrive: one thread per camera encodes each new frame
as soon as the camera delivers it, so the policy tick only reads the newest features.

With one intra-op thread per onnxruntime session the two cameras' encoders use the two
cores of a 2-core computer at once, and an encoder slower than a tick (the paper-size
ResNet-18) costs feature age, not the tick's deadline. A failure of the encoder (NaN, an
onnxruntime error) is kept and raised in the thread that reads the features.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from civil.runtime.cameras import Camera, Frame

log = logging.getLogger(__name__)

T = TypeVar("T")

# How long an encoder thread waits for a frame before it looks at its stop flag again.
_POLL_S = 0.1
# The ready interval is the median of this many intervals between successive features.
_INTERVALS = 15


@dataclass(frozen=True)
class Encoded(Generic[T]):
    """One frame's features."""

    frame: Frame
    features: T
    encode_ms: float  # the encoder's own time on this frame
    ready: float  # time.monotonic() when the features were ready


class CameraEncoder(Generic[T]):
    """Encodes the camera's frames on its own thread as they arrive; :meth:`latest` gives
    the newest frame's features and raises what the encoder raised, if it failed."""

    def __init__(self, camera: Camera, encode: Callable[[Any], T]) -> None:
        self.camera = camera
        self._encode = encode
        self._cond = threading.Condition()
        self._latest: Encoded[T] | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self.encoded = 0
        self._intervals: deque[float] = deque(maxlen=_INTERVALS)
        self._thread = threading.Thread(
            target=self._run, name=f"civil-encode-{camera.name}", daemon=True
        )
        self._thread.start()

    def _run(self) -> None:
        after = float("-inf")  # the arrival time of the last frame encoded
        while not self._stop.is_set():
            frame = self.camera.wait_newer(after, _POLL_S)
            if frame is None or self._stop.is_set():
                continue
            after = frame.received
            t0 = time.perf_counter()
            try:
                features = self._encode(frame.pixels)
            except Exception as exc:  # raised where the features are read
                log.error("camera %s: encoder failed: %s", self.camera.name, exc)
                with self._cond:
                    self._error = exc
                    self._cond.notify_all()
                return
            done = Encoded(frame, features, (time.perf_counter() - t0) * 1e3, time.monotonic())
            with self._cond:
                if self._latest is not None:
                    self._intervals.append(done.ready - self._latest.ready)
                self._latest = done
                self.encoded += 1
                self._cond.notify_all()

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def latest(self) -> Encoded[T] | None:
        """The newest frame's features (None before the first)."""
        with self._cond:
            self._check()
            return self._latest

    def ready_interval(self) -> float | None:
        """The median interval (s) between successive features becoming ready, over the last
        few: the camera's frame period, or the encoder's own where it is slower and skips
        frames. None before three features."""
        with self._cond:
            return self._median_interval()

    def timing(self) -> tuple[float, float] | None:
        """When the newest features became ready (time.monotonic()) and :meth:`ready_interval`;
        None before three features. Never raises: the encoder's failure is :meth:`latest`'s."""
        with self._cond:
            interval = self._median_interval()
            if interval is None or self._latest is None:
                return None
            return self._latest.ready, interval

    def _median_interval(self) -> float | None:
        """Under the lock: :meth:`ready_interval`."""
        if len(self._intervals) < 2:
            return None
        return float(sorted(self._intervals)[len(self._intervals) // 2])

    def wait_for(self, frame: Frame, timeout: float) -> Encoded[T] | None:
        """The features of ``frame`` or of one that arrived after it, waiting up to
        ``timeout`` s for them (None when they are not ready by then)."""
        return self._wait(lambda e: e.frame.received >= frame.received, timeout)

    def wait_newer(self, after: float, timeout: float) -> Encoded[T] | None:
        """The features of a frame that arrived after ``after`` (time.monotonic()), waiting
        up to ``timeout`` s for them (None when they are not ready by then)."""
        return self._wait(lambda e: e.frame.received > after, timeout)

    def _wait(self, wanted: Callable[[Encoded[T]], bool], timeout: float) -> Encoded[T] | None:
        def ready() -> bool:
            return self._latest is not None and wanted(self._latest)

        with self._cond:
            self._cond.wait_for(lambda: self._error is not None or ready(), timeout)
            self._check()
            return self._latest if ready() else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
