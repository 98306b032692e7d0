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


def test_the_extrapolation_counts_each_kind_of_epoch_at_its_own_cost(
    bench_train, monkeypatch
) -> None:
    """The recipe (30 end-to-end epochs of 70, 10 of phase 2) from a short training of 2
    end-to-end, 2 cached and 2 phase-2 epochs: the end-to-end median times 30; the first
    cached epoch (it encodes the cache) once and the second for the other 39; likewise
    phase 2. The schedule the recipe replaced has no cached epochs."""
    from civil.trainer.config import preset

    cfg = preset("fast", "civil")
    asked: list[dict] = []

    def short_training(data, method, demos, threads, settings):
        asked.append(settings)
        if settings["train.encoder_epochs"]:
            h = {"phase": [1, 1, 1, 1, 2, 2], "epoch": [0, 1, 2, 3, 4, 5]}
            h["seconds"] = [20.0, 42.0, 52.0, 54.0, 74.0, 84.0]
        else:
            h = {"phase": [1, 1, 2, 2], "epoch": [0, 1, 2, 3]}
            h["seconds"] = [30.0, 60.0, 80.0, 90.0]
        return 0.0, h, cfg

    monkeypatch.setattr(bench_train, "_civil_train", short_training)
    got = bench_train.extrapolated(None, "civil", 40, 2, 2, {})
    assert asked[-1]["train.epochs"] == 4 and asked[-1]["train.encoder_epochs"] == 2
    e2e, cached, p2 = 21.0 * 30, 10.0 + 39 * 2.0, 20.0 + 9 * 10.0
    assert got == pytest.approx(
        {"wall_s": e2e + cached + p2, "phase1_end_to_end_s": e2e, "phase1_policy_s": cached,
         "phase2_s": p2}
    )  # fmt: skip
    old = bench_train.extrapolated(None, "civil", 40, 2, 2, next(iter(bench_train.TRIALS.values())))
    assert asked[-1]["train.encoder_epochs"] == 0
    assert old == pytest.approx(
        {"wall_s": 30.0 * 100 + 20.0 + 19 * 10.0, "phase1_end_to_end_s": 3000.0,
         "phase1_policy_s": 0.0, "phase2_s": 210.0}
    )  # fmt: skip
