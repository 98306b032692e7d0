"""Camera capture: each camera on its own thread, the latest frame wins, every frame with
its capture time. Sources: a driver's Zenoh camera stream, or an OpenCV device or file.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import zenoh

from civil.runtime.protocol import CameraFrame, Encoding, Keys
from civil.runtime.transport import Latest

log = logging.getLogger(__name__)


class CameraError(RuntimeError):
    """A camera that cannot be opened or read."""


@dataclass(frozen=True)
class Frame:
    pixels: np.ndarray  # (H, W, 3) uint8, RGB
    capture_time: float  # the source's clock, s (driver clock for Zenoh streams)
    received: float  # local time.monotonic() when it arrived, s
    seq: int


class Camera(Protocol):
    name: str

    def latest(self) -> Frame | None: ...

    def wait_newer(self, after: float, timeout: float) -> Frame | None:
        """The newest frame once one arrived after local time ``after`` (its ``received``),
        waiting up to ``timeout`` s (None if none did)."""
        ...

    def close(self) -> None: ...


def to_rgb(frame: CameraFrame) -> np.ndarray:
    if frame.encoding is Encoding.RGB8:
        return frame.pixels
    if frame.encoding is Encoding.BGR8:
        return frame.pixels[:, :, ::-1]
    return np.repeat(frame.pixels[:, :, None], 3, axis=2)


class ZenohCamera:
    """Frames from ``civil/<robot>/camera/<name>``, decoded on Zenoh's thread."""

    def __init__(self, session: zenoh.Session, keys: Keys, name: str) -> None:
        self.name = name
        self._sub = Latest(session, keys.camera(name), CameraFrame.decode)

    def latest(self) -> Frame | None:
        msg, received = self._sub.get()
        if msg is None:
            return None
        return Frame(to_rgb(msg), msg.capture_time, received, msg.seq)

    def wait_newer(self, after: float, timeout: float) -> Frame | None:
        if self._sub.wait_newer(after, timeout) is None:
            return None
        return self.latest()

    @property
    def dropped(self) -> int:
        return self._sub.counter.dropped

    def close(self) -> None:
        self._sub.close()


class OpenCVCamera:
    """A webcam (device index) or a video file read by OpenCV on its own thread.

    A file plays at its own frame rate, as a camera would deliver it, and stops at its end
    (the runtime then sees stale frames and stops the arm)."""

    def __init__(self, name: str, source: int | str) -> None:
        self.name = name
        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise CameraError(f"camera {name!r}: cannot open {source!r}")
        self._is_file = isinstance(source, str)
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self._period = 1.0 / fps if self._is_file and fps and fps > 0 else 0.0
        self._lock = threading.Condition()
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self.ended = False
        self._thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        t0 = time.monotonic()
        while not self._stop.is_set():
            ok, bgr = self._cap.read()
            now = time.monotonic()
            if not ok:
                self.ended = True
                log.warning("camera %s: no more frames", self.name)
                return
            seq += 1
            with self._lock:
                self._latest = Frame(np.ascontiguousarray(bgr[:, :, ::-1]), now, now, seq)
                self._lock.notify_all()
            if self._period:
                self._stop.wait(max(0.0, t0 + seq * self._period - time.monotonic()))

    def latest(self) -> Frame | None:
        with self._lock:
            return self._latest

    def wait_newer(self, after: float, timeout: float) -> Frame | None:
        with self._lock:
            self._lock.wait_for(
                lambda: self._latest is not None and self._latest.received > after, timeout
            )
            f = self._latest
            return f if f is not None and f.received > after else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._cap.release()


def fit(pixels: np.ndarray, width: int, height: int) -> np.ndarray:
    """Centre-crop to the target aspect ratio, then resize to (height, width)."""
    h, w = pixels.shape[:2]
    if (h, w) == (height, width):
        return pixels
    target = width / height
    if w / h > target:
        new_w = round(h * target)
        x0 = (w - new_w) // 2
        pixels = pixels[:, x0 : x0 + new_w]
    elif w / h < target:
        new_h = round(w / target)
        y0 = (h - new_h) // 2
        pixels = pixels[y0 : y0 + new_h]
    interp = cv2.INTER_AREA if pixels.shape[0] > height else cv2.INTER_LINEAR
    return np.ascontiguousarray(cv2.resize(pixels, (width, height), interpolation=interp))


def parse_camera(spec: str) -> tuple[str, int | str]:
    """``static=0`` -> ("static", 0); ``ego=clip.mp4`` -> ("ego", "clip.mp4")."""
    name, sep, source = spec.partition("=")
    if not sep or not name or not source:
        raise CameraError(f"--camera must look like NAME=DEVICE or NAME=FILE, got {spec!r}")
    return name, int(source) if source.isdigit() else source
