"""civil.analysis.feature_error: encoder position errors per kind of recorded frame, the
driven play episodes apart."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from civil.analysis import feature_error

ROOT = Path(__file__).resolve().parents[2]


def test_position_error_is_in_millimetres_over_seen_markers() -> None:
    import torch

    from civil.trainer.config import ModelConfig
    from civil.trainer.model import CivilModel

    model = CivilModel(ModelConfig(), with_causal=False)
    model.marker_mean.fill_(0.2)
    model.marker_std.fill_(0.1)
    markers = torch.tensor([[0.3, 0.1, 0.9, 0.0, 0.0, 0.0], [float("nan")] * 6])
    explicit = (markers - 0.2) / 0.1
    explicit[0, 0] += 0.1  # 1 cm off in x
    err = feature_error.position_error_mm(explicit, markers, model)
    np.testing.assert_allclose(err, [10.0], rtol=1e-4)  # the unseen row does not count


def test_position_r2_is_one_when_exact_and_zero_at_the_mean() -> None:
    import torch

    from civil.trainer.config import ModelConfig
    from civil.trainer.model import CivilModel

    model = CivilModel(ModelConfig(), with_causal=False)
    rng = np.random.default_rng(0)
    markers = torch.tensor(rng.normal(0.5, 0.1, (50, 6)), dtype=torch.float32)
    model.marker_mean.copy_(markers.mean(0))
    model.marker_std.copy_(markers.std(0))
    exact = (markers - model.marker_mean) / model.marker_std
    np.testing.assert_allclose(feature_error.position_r2(exact, markers, model), 1.0, atol=1e-5)
    at_mean = torch.zeros_like(markers)
    np.testing.assert_allclose(feature_error.position_r2(at_mean, markers, model), 0.0, atol=1e-5)


def test_feature_error_reports_both_encoders_per_split(
    tiny_pick_dataset: Path, tmp_path: Path, capsys
) -> None:
    from civil.trainer.checkpoint import save_checkpoint
    from civil.trainer.config import preset
    from civil.trainer.train import train

    # A report over any trained model: precise BatchNorm and phase 1's play frames, which
    # the trainer's own tests cover, would triple this training's time.
    cfg = preset(
        "fast",
        "civil",
        epochs=1,
        encoder_epochs=0,  # the one epoch end to end
        phase2_epochs=1,
        batch_windows=64,
        static_size=(48, 48),
        ego_size=(32, 32),
        precise_norm=False,
        phase1_play_frames=0,
    )
    result = train(tiny_pick_dataset, cfg)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, result.model, result.config, result.meta, result.history)
    assert feature_error.main([str(ckpt), str(tiny_pick_dataset), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["splits"]
    assert set(rows) == {"train demos", "val demos", "play"}
    for row in rows.values():
        assert row["f_psi_median_mm"] > 0 and row["c_lambda_median_mm"] > 0
        assert row["l_causal"] >= 0
        assert len(row["f_psi_r2_xyz"]) == 3 and all(v <= 1.0 for v in row["f_psi_r2_xyz"])


@pytest.fixture(scope="module")
def rollout_data(tiny_pick_dataset: Path, tmp_path_factory) -> Path:
    """A copy of the tiny pick dataset with its 2 play episodes added again as a model's
    rollouts (``driven_by``, as a rollout records it): 2 expert play episodes, then 2
    driven ones."""
    import shutil

    from civil.dataset.format import Dataset, DatasetWriter

    out = tmp_path_factory.mktemp("rollouts") / "pick+rollouts.hdf5"
    shutil.copyfile(tiny_pick_dataset, out)
    with Dataset(tiny_pick_dataset) as ds:
        meta = ds.meta
        play = [ds.episode(n, play=True) for n in ds.names(play=True)]
    writer = DatasetWriter(out, meta, append=True)
    for ep in play:
        ep.attrs["driven_by"] = str(ROOT / "runtime" / "models" / "pick")
        writer.add(ep, play=True)
    writer.consolidate()
    return out


def test_feature_error_reports_the_rollouts_apart(
    rollout_data: Path, tmp_path: Path, capsys
) -> None:
    from civil.dataset.format import Dataset
    from civil.trainer.checkpoint import save_checkpoint
    from civil.trainer.config import preset
    from civil.trainer.train import train

    cfg = preset(
        "fast",
        "civil",
        demos=6,
        play=2,  # the expert's play only
        epochs=1,
        encoder_epochs=0,  # the one epoch end to end
        phase2_epochs=1,
        batch_windows=64,
        static_size=(48, 48),
        ego_size=(32, 32),
        precise_norm=False,
        phase1_play_frames=0,
    )
    result = train(rollout_data, cfg)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, result.model, result.config, result.meta, result.history)
    assert feature_error.driven_play(rollout_data, 4) == [False, False, True, True]
    with Dataset(rollout_data) as ds:
        lengths = [len(ds.episode(n, play=True)) for n in ds.names(play=True)]
    argv = [str(ckpt), str(rollout_data), "--json"]
    assert feature_error.main(argv) == 0  # the checkpoint's 2 play episodes: the expert's
    assert "rollouts" not in json.loads(capsys.readouterr().out)["splits"]
    assert feature_error.main([*argv, "--play", "-1"]) == 0
    splits = json.loads(capsys.readouterr().out)["splits"]
    assert splits["play"]["frames"] == sum(lengths[:2])
    assert splits["rollouts"]["frames"] == sum(lengths[2:])
    assert np.isfinite(splits["rollouts"]["c_lambda_median_mm"])
