"""bench/bench_train.py: each kind of training step of the fast preset, timed as the
trainer takes it, and the phase times of a whole training read from its history."""

from __future__ import annotations

from dataclasses import replace

import pytest


def test_each_kind_of_step_of_the_fast_preset(bench_train) -> None:
    from civil.trainer.config import preset

    cfg = replace(preset("fast", "civil"), bf16=False)
    row = bench_train.step_times(cfg, steps=1)
    assert row["windows_per_batch"] == 32  # the preset's batch, in its chunks of 4
    # 8 chunks of 4 windows of 5 steps: 8 frames each, and the preset's 24 play frames
    assert row["frames_per_batch"] == 32 // 4 * (4 + 4) + 24
    for key in ("phase1_end_to_end_s", "phase1_policy_cached_s", "phase2_s"):
        assert row[key] > 0
    # a step without images is cheaper than one through the encoders
    assert row["phase1_policy_cached_s"] < row["phase1_end_to_end_s"]


def test_phase_times_split_a_history_at_the_frozen_encoders(bench_train) -> None:
    from civil.trainer.config import preset

    cfg = replace(preset("fast", "civil"), epochs=4, encoder_epochs=2, phase2_epochs=2)
    history = {"phase": [1, 1, 1, 1, 2, 2], "epoch": [0, 1, 2, 3, 4, 5]}
    history["seconds"] = [10.0, 20.0, 21.0, 22.0, 30.0, 38.0]
    got = bench_train._phase_times(history, cfg)
    assert got == pytest.approx(
        {"phase1_end_to_end_s": 20.0, "phase1_policy_s": 2.0, "phase2_s": 16.0}
    )
