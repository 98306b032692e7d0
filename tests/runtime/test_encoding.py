"""The encoder threads: each camera's frames encoded as they arrive, on the shipped model
in real onnxruntime, from a real Zenoh camera stream on loopback (the mini driver's) and
from a video file through OpenCV."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from civil.runtime.app import SHIPPED_MODEL
from civil.runtime.cameras import OpenCVCamera, ZenohCamera
from civil.runtime.encoding import CameraEncoder
from civil.runtime.loop import LoopConfig, phase_correction
from civil.runtime.policy import ModelOutputError, PolicyRunner
from civil.runtime.transport import open_client_session

from .minidriver import MiniDriver


@pytest.fixture
def zenoh_cameras():
    d = MiniDriver("encoding")
    session = open_client_session(d.settings)
    cams = {name: ZenohCamera(session, d.keys, name) for name in ("static", "ego")}
    try:
        yield cams
    finally:
        for c in cams.values():
            c.close()
        session.close()
        d.close()


def test_each_frame_is_encoded_once_as_it_arrives(zenoh_cameras) -> None:
    runner = PolicyRunner(SHIPPED_MODEL)
    static = CameraEncoder(zenoh_cameras["static"], runner.encode_static)
    ego = CameraEncoder(zenoh_cameras["ego"], runner.encode_ego)
    try:
        first = static.wait_for(zenoh_cameras["static"].wait_newer(-1.0, 5.0), 5.0)
        assert first is not None
        time.sleep(1.05)  # about 10 more frames at 10 Hz
        later = static.latest()
        assert later is not None and later.frame.seq > first.frame.seq
        # One encoding per frame: no frame twice, none skipped at this rate.
        assert later.frame.seq - first.frame.seq + 1 >= static.encoded >= 8
        # The features are the encoder's on that very frame, ready after it arrived.
        again = runner.encode_static(later.frame.pixels)
        np.testing.assert_array_equal(later.features.explicit, again.explicit)
        np.testing.assert_array_equal(later.features.implicit, again.implicit)
        assert later.ready >= later.frame.received and later.encode_ms > 0
        e = ego.latest()
        assert e is not None
        np.testing.assert_array_equal(e.features, runner.encode_ego(e.frame.pixels))
    finally:
        static.close()
        ego.close()


def _failing_after(n: int, calls: list[int]):
    """The shipped static encoder, which fails as on a NaN from its (n+1)-th frame on;
    each call appended to ``calls``."""
    runner = PolicyRunner(SHIPPED_MODEL)

    def encode(rgb: np.ndarray):
        calls.append(1)
        if len(calls) > n:
            raise ModelOutputError("static encoder returned NaN or inf")
        return runner.encode_static(rgb)

    return encode


def test_the_ready_interval_is_the_cameras_period_and_the_timing_never_raises(
    zenoh_cameras,
) -> None:
    """The mini driver's cameras run at 10 Hz: successive features come 0.1 s apart."""
    calls: list[int] = []
    enc = CameraEncoder(zenoh_cameras["static"], _failing_after(12, calls))
    try:
        assert enc.ready_interval() is None and enc.timing() is None
        deadline = time.monotonic() + 5.0
        while enc.encoded < 12 and time.monotonic() < deadline:  # all the encoder will give
            time.sleep(0.02)
        interval = enc.ready_interval()
        assert interval is not None and 0.08 < interval < 0.12, interval
        timing = enc.timing()
        assert timing is not None
        # timing() gives the newest features' readiness, also after the encoder failed
        # (latest() raises that failure, on the frame after the twelfth)
        deadline = time.monotonic() + 5.0
        with pytest.raises(ModelOutputError):
            while time.monotonic() < deadline:
                enc.latest()
                time.sleep(0.02)
        assert enc.timing() == timing
    finally:
        enc.close()


def test_a_tick_moves_toward_falling_just_after_the_features() -> None:
    period, step, lag = 0.1, 0.01, 0.004
    # 30 ms after features ready: 10 ms earlier (at most a step), 26 ms once within reach
    assert phase_correction(1.030, 0.0, 0.1, lag, step) == pytest.approx(step)
    assert phase_correction(1.030, 0.0, 0.1, lag, 0.05) == pytest.approx(0.026)
    # 20 ms before the next features (80 ms after the last): later, not a period earlier
    assert phase_correction(1.080, 0.0, 0.1, lag, step) == pytest.approx(-step)
    assert phase_correction(1.080, 0.0, 0.1, lag, 0.05) == pytest.approx(-0.024)
    # on phase: nothing moves, whichever of the readies is meant
    assert phase_correction(5.004, 0.0, 0.1, lag, step) == pytest.approx(0.0, abs=1e-9)
    assert phase_correction(5.004, 4.9, 0.1, lag, step) == pytest.approx(0.0, abs=1e-9)
    # a 30 Hz camera: the nearest of its readies, within half its period
    assert abs(phase_correction(1.0, 0.0, 1 / 30, lag, step)) <= 1 / 60
    # repeated, the phase converges: ticks end `lag` after the features
    tick = 0.0493
    for _ in range(20):
        tick += period - phase_correction(tick + period, 0.0, 0.1, lag, step)
    assert (tick - lag + 0.05) % 0.1 - 0.05 == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="phase_step_periods"):
        LoopConfig(phase_step_periods=0.6)
    with pytest.raises(ValueError, match="feature_lag_s"):
        LoopConfig(feature_lag_s=-0.001)


def test_wait_for_a_newer_frame_times_out_with_none_when_none_comes(zenoh_cameras) -> None:
    runner = PolicyRunner(SHIPPED_MODEL)
    enc = CameraEncoder(zenoh_cameras["ego"], runner.encode_ego)
    try:
        frame = zenoh_cameras["ego"].wait_newer(-1.0, 5.0)
        assert enc.wait_for(frame, 5.0) is not None
        future = type(frame)(frame.pixels, frame.capture_time, time.monotonic() + 60.0, frame.seq)
        t0 = time.monotonic()
        assert enc.wait_for(future, 0.3) is None
        assert 0.25 < time.monotonic() - t0 < 2.0
    finally:
        enc.close()


def test_an_encoder_failure_is_raised_where_the_features_are_read(zenoh_cameras) -> None:
    calls: list[int] = []
    enc = CameraEncoder(zenoh_cameras["static"], _failing_after(2, calls))
    try:
        deadline = time.monotonic() + 5.0
        with pytest.raises(ModelOutputError, match="static encoder"):
            while time.monotonic() < deadline:
                enc.latest()
                time.sleep(0.02)
        with pytest.raises(ModelOutputError):  # and it stays failed
            enc.wait_for(zenoh_cameras["static"].latest(), 0.1)
    finally:
        enc.close()
    assert len(calls) == 3  # the thread stopped at the failure


def test_a_video_file_camera_wakes_its_encoder_per_frame(tmp_path: Path) -> None:
    video = tmp_path / "ego.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (84, 84))
    for i in range(20):  # 1 s of frames
        writer.write(np.full((84, 84, 3), 40 + 8 * i, np.uint8))
    writer.release()
    runner = PolicyRunner(SHIPPED_MODEL)
    cam = OpenCVCamera("ego", str(video))
    enc = CameraEncoder(cam, runner.encode_ego)
    try:
        time.sleep(1.5)  # past the file's end
        assert cam.ended
        last = enc.latest()
        assert last is not None and last.frame.seq == 20
        assert enc.encoded >= 15  # at 20 frames/s the encoder keeps up, about every frame
        assert cam.wait_newer(last.frame.received, 0.2) is None  # nothing after the end
    finally:
        enc.close()
        cam.close()
