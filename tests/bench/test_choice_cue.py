"""bench/choice_cue.py: what the other marked object's position says about the target's."""

from __future__ import annotations

import json

import numpy as np
import pytest


def test_light_training_scenes_mirror_the_buttons_sides(choice_cue, capsys) -> None:
    """Light's training scenes put one button on each side of the table, so the other
    button's y nearly says the target's; its test scenes place both anywhere."""
    assert choice_cue.main(["--tasks", "light", "--scenes", "60", "--json"]) == 0
    (train,) = json.loads(capsys.readouterr().out)
    assert train["y_r2"] > 0.6 and train["x_r2"] < 0.2, train
    assert train["y_residual_mm"] < train["y_target_spread_mm"] / 1.5
    assert choice_cue.main(["--tasks", "light", "--split", "test", "--scenes", "60", "--json"]) == 0
    (test,) = json.loads(capsys.readouterr().out)
    assert test["y_r2"] < 0.4, test


def test_the_fit_is_exact_where_the_other_object_says_all(choice_cue, monkeypatch) -> None:
    rng = np.random.default_rng(0)
    other = rng.uniform(-0.2, 0.2, (50, 2))
    target = np.column_stack([0.5 - other[:, 0], -other[:, 1]])  # mirrored through a point
    monkeypatch.setattr(choice_cue, "positions", lambda *a: (target, other))
    row = choice_cue.cue("light", "train", 50)
    assert row["x_r2"] == pytest.approx(1.0) and row["y_r2"] == pytest.approx(1.0)
    assert row["x_residual_mm"] == pytest.approx(0.0, abs=1e-6)


def test_too_few_scenes_is_one_line(choice_cue, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        choice_cue.main(["--scenes", "2"])
    assert exc.value.code == 2
    assert "--scenes must be at least 3" in capsys.readouterr().err
