"""Telemetry's cost, side by side in one run: bytes per second of a saved recording (less
the meshes and blueprint every recording starts with), its chunks, and CPU per policy tick, for camera images raw against JPEG, and for Rerun's
default chunk batching (200 ms, the runtime's before issue 40) against the runtime's.

    python bench/bench_telemetry.py [--seconds 20] [--json]

Each mode drives :class:`Telemetry` directly (no robot, no model) with synthetic ticks at
the policy's 10 Hz, each carrying a new 200x200 static and 84x84 hand image: a lit table
with coloured blocks that move from tick to tick, plus sensor noise (sigma 2 levels), so
that JPEG sees what a camera gives it rather than flat colour or pure noise. "thread CPU"
is the telemetry thread's own (``time.thread_time``, kept by Telemetry per tick); "process
CPU" adds the SDK's threads (batching, encoding, writing) and the pacing loop, which idles.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from civil.runtime import telemetry
from civil.runtime.telemetry import Telemetry, TelemetrySettings, Tick

RATE_HZ = 10.0
K_STATIC = np.array([[205.0, 0, 100], [0, 205.0, 100], [0, 0, 1]])
K_EGO = np.array([[54.7, 0, 42], [0, 54.7, 42], [0, 0, 1]])
READY_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])  # rad
# mode: (raw images, Rerun's default batching)
MODES = {
    "raw, default batching": (True, True),
    "raw": (True, False),
    "jpeg": (False, False),
}


def scene_image(side: int, t: float, rng: np.random.Generator) -> np.ndarray:
    """(side, side, 3) uint8: a shaded table, three blocks moving with time t (s), noise."""
    y, x = np.mgrid[0:side, 0:side] / side
    img = np.stack([150 + 60 * y, 120 + 50 * y, 90 + 40 * x], axis=-1)
    for k, color in enumerate(((220, 30, 30), (30, 180, 50), (30, 50, 220))):
        cx = 0.3 + 0.2 * k + 0.1 * np.sin(t + k)
        cy = 0.5 + 0.15 * np.cos(0.7 * t + k)
        inside = (np.abs(x - cx) < 0.06) & (np.abs(y - cy) < 0.06)
        img[inside] = color
    img += rng.normal(0.0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def count_chunks(rrd: Path) -> int:
    from rerun.chunk import RrdReader  # noqa: PLC0415

    return sum(1 for _ in RrdReader(rrd).stream())


def run_mode(raw: bool, default_batching: bool, seconds: float, work: Path) -> dict[str, float]:
    rrd = work / f"{'raw' if raw else 'jpeg'}-{'default' if default_batching else 'ours'}.rrd"
    saved = telemetry.BATCH_FLUSH_S, telemetry.BATCH_FLUSH_BYTES
    if default_batching:  # Rerun's ChunkBatcherConfig.DEFAULT
        telemetry.BATCH_FLUSH_S, telemetry.BATCH_FLUSH_BYTES = 0.2, 2 << 20
    try:
        tel = Telemetry(
            TelemetrySettings(mode="save", path=rrd, raw_images=raw), K_STATIC, None, ego_K=K_EGO
        )
    finally:
        telemetry.BATCH_FLUSH_S, telemetry.BATCH_FLUSH_BYTES = saved
    rng = np.random.default_rng(0)
    n = round(seconds * RATE_HZ)
    if n == 0:  # what every recording starts with: the blueprint, the Franka's meshes
        tel.close(timeout=10.0)
        return {"bytes": rrd.stat().st_size}
    cpu0, t0 = time.process_time(), time.monotonic()
    for i in range(n):
        t = i / RATE_HZ
        tel.put(
            Tick(
                time=t,
                tick=i,
                q=READY_Q + 0.1 * np.sin(t),
                gripper_width=0.04,
                target=np.zeros(7),
                commanded=np.zeros(7),
                gripper_command=0.0,
                markers_cam=np.array([[0.0, 0.0, 0.9]]),
                latency_ms={"encode": 3.0, "policy": 1.0},
                static_image=scene_image(200, t, rng),
                ego_image=scene_image(84, t, rng),
                episode_tick=i,
            )
        )
        delay = t0 + (i + 1) / RATE_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    tel.close(timeout=10.0)
    cpu, wall = time.process_time() - cpu0, time.monotonic() - t0
    # The image making above is the bench's, not telemetry's: time it alone and take it out.
    img0 = time.process_time()
    for i in range(n):
        scene_image(200, i / RATE_HZ, rng), scene_image(84, i / RATE_HZ, rng)
    cpu -= time.process_time() - img0
    return {
        "ticks": n,
        "seconds": wall,
        "bytes": rrd.stat().st_size,
        "chunks": count_chunks(rrd),
        "thread_cpu_ms_per_tick": 1e3 * tel.tick_cpu_s / max(tel.ticks_logged, 1),
        "process_cpu_ms_per_tick": 1e3 * cpu / n,
        "dropped": tel.dropped,
    }


def with_rates(row: dict[str, float], static_bytes: int) -> dict[str, float]:
    """bytes per second of the stream, less what every recording holds once."""
    seconds = row["ticks"] / RATE_HZ
    return row | {"bytes_per_s": (row.pop("bytes") - static_bytes) / seconds}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=20.0, help="recorded time per mode (s)")
    p.add_argument("--json", action="store_true", help="print the results as one JSON line")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-telemetry-") as tmp:
        static_bytes = int(run_mode(False, False, 0.0, Path(tmp))["bytes"])
        rows = {
            name: with_rates(run_mode(raw, default, args.seconds, Path(tmp)), static_bytes)
            for name, (raw, default) in MODES.items()
        }
    if args.json:
        print(json.dumps({"rate_hz": RATE_HZ, "static_bytes": static_bytes, "modes": rows}))
        return 0
    print(f"{args.seconds:.0f} s per mode at {RATE_HZ:.0f} Hz, 200x200 + 84x84 images per tick")
    print(f"every recording starts with {static_bytes / 1e6:.1f} MB (blueprint, meshes)")
    print(
        f"{'mode':<24}{'kB/s':>9}{'chunks':>8}{'thread CPU ms/tick':>20}"
        f"{'process CPU ms/tick':>21}{'dropped':>9}"
    )
    for name, r in rows.items():
        print(
            f"{name:<24}{r['bytes_per_s'] / 1e3:>9.1f}{r['chunks']:>8}"
            f"{r['thread_cpu_ms_per_tick']:>20.2f}{r['process_cpu_ms_per_tick']:>21.2f}"
            f"{r['dropped']:>9}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
