"""PolicyRunner: the session settings it is given, the variant it reports; on the shipped
model in real onnxruntime."""

from __future__ import annotations

import numpy as np
import pytest

from civil.runtime.app import SHIPPED_MODEL
from civil.runtime.model_dir import SessionSettings
from civil.runtime.policy import PolicyRunner


def _frames(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (
        rng.integers(0, 256, (200, 200, 3), dtype=np.uint8),
        rng.integers(0, 256, (84, 84, 3), dtype=np.uint8),
    )


@pytest.mark.parametrize(
    "settings",
    [
        SessionSettings(intra_op_threads=2),
        SessionSettings(graph_optimization="basic"),
        SessionSettings(mem_arena=False),
        SessionSettings(execution_mode="parallel"),
    ],
    ids=["2 threads", "basic optimisation", "no arena", "parallel"],
)
def test_every_session_setting_runs_the_same_model(settings: SessionSettings) -> None:
    static, ego = _frames(7)
    state = np.zeros(8, np.float32)
    actions = []
    for s in (SessionSettings(), settings):
        runner = PolicyRunner(SHIPPED_MODEL, settings=s)
        runner.push(state, runner.encode_static(static), runner.encode_ego(ego))
        actions.append(runner.act())
    np.testing.assert_allclose(actions[0], actions[1], atol=1e-4)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"intra_op_threads": 0}, "intra_op_threads"),
        ({"graph_optimization": "max"}, "graph_optimization"),
        ({"execution_mode": "async"}, "execution_mode"),
    ],
)
def test_bad_session_settings_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SessionSettings(**kwargs)


def test_the_shipped_model_reports_float32() -> None:
    runner = PolicyRunner(SHIPPED_MODEL)
    assert runner.precision == "float32" and runner.meta.calibration is None
    assert runner.meta.describe().endswith("float32 encoders")
