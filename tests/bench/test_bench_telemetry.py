"""bench/bench_telemetry.py: the modes side by side, a short run of each."""

from __future__ import annotations

import pytest

from tests.bench.conftest import load_bench

pytest.importorskip("rerun")


def test_jpeg_recordings_are_smaller_than_raw_and_nothing_is_dropped(tmp_path) -> None:
    bench = load_bench("bench_telemetry")
    static = int(bench.run_mode(False, False, 0.0, tmp_path)["bytes"])
    rows = {
        name: bench.with_rates(bench.run_mode(raw, default, 1.0, tmp_path), static)
        for name, (raw, default) in bench.MODES.items()
    }
    assert static > 1_000_000  # the Franka's meshes
    raw, jpeg = rows["raw"], rows["jpeg"]
    assert raw["ticks"] == jpeg["ticks"] == 10
    # raw: at least the pixels, 10 x (200 x 200 + 84 x 84) x 3 bytes a second
    assert raw["bytes_per_s"] > 10 * (200 * 200 + 84 * 84) * 3
    assert jpeg["bytes_per_s"] < raw["bytes_per_s"] / 4
    assert raw["chunks"] < rows["raw, default batching"]["chunks"]  # batched per second
    for r in rows.values():
        assert r["dropped"] == 0 and r["thread_cpu_ms_per_tick"] > 0
