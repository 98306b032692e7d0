"""The distractor probe: where a gripper closing counts, and one real rollout of the
shipped model."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def distractor():
    spec = importlib.util.spec_from_file_location("distractor", ROOT / "bench" / "distractor.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["distractor"] = module
    spec.loader.exec_module(module)
    return module


def test_closing_is_put_on_the_nearest_spot_within_reach(distractor) -> None:
    red, green = np.array([0.5, 0.1]), np.array([0.45, -0.2])
    classify = distractor.classify
    assert classify(None, red, green) == "never"
    assert classify(np.array([0.51, 0.11]), red, green) == "red"
    assert classify(np.array([0.45, -0.18]), red, green) == "green"
    assert classify(np.array([0.60, 0.10]), red, green) == "red+offset"  # the training offset
    assert classify(np.array([0.55, 0.10]), red, green) == "elsewhere"  # 5 cm from either


def test_probe_runs_the_shipped_model_and_summarises(distractor, capsys) -> None:
    model = ROOT / "runtime" / "models" / "pick"
    assert distractor.main([str(model), "--episodes", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)[str(model)]
    assert summary["episodes"] == 1
    assert sum(summary[f"closed_{k}"] for k in distractor.OUTCOMES) == pytest.approx(1.0)
    # The shipped model's explicit features place the block within a few centimetres.
    assert summary["marker_error_mm_median"] < 50
