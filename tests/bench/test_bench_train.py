"""bench/bench_train.py: a phase-1 step of the fast preset, timed as the trainer takes it."""

from __future__ import annotations


def test_a_timed_step_of_the_fast_preset(bench_train) -> None:
    row = bench_train.throughput("fast", bf16=False, steps=1)
    assert row["windows_per_batch"] == 32  # the preset's batch, in its chunks of 4
    assert row["frames_per_batch"] == 32 // 4 * (4 + 4)  # 8 chunks of 4 windows of 5 steps
    assert row["step_s_median"] > 0
    assert row["samples_per_s"] == row["windows_per_batch"] / row["step_s_median"]
