"""Play data from a policy's own rollouts (bench/onpolicy_play.py), and phase 2 trained
on it with civil-train --phase2-from --play."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from civil.dataset.format import Dataset

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "runtime" / "models" / "pick"


@pytest.fixture(scope="module")
def rollout_data(onpolicy_play, tiny_pick_dataset: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("onpolicy") / "pick+rollouts.hdf5"
    argv = [str(MODEL), str(tiny_pick_dataset), "--out", str(out), "--episodes", "2"]
    assert onpolicy_play.main([*argv, "--max-steps", "8"]) == 0
    return out


def test_rollouts_are_appended_as_annotated_play_to_a_copy(
    onpolicy_play, rollout_data: Path, tiny_pick_dataset: Path
) -> None:
    from civil.sim_robot.env import SimEnv
    from civil.sim_robot.tasks import sample_scenario

    with Dataset(tiny_pick_dataset) as ds:
        before = (len(ds.names()), len(ds.names(play=True)))
        seed = int(ds.group(ds.names()[0]).attrs["source_index"])
    with Dataset(rollout_data) as ds:
        assert (len(ds.names()), len(ds.names(play=True))) == (before[0], before[1] + 2)
        new = [ds.episode(n, play=True) for n in ds.names(play=True)[before[1] :]]
    with Dataset(tiny_pick_dataset) as ds:  # the source is left as it was
        assert (len(ds.names()), len(ds.names(play=True))) == before
    for i, ep in enumerate(new):
        index = onpolicy_play.ROLLOUT_SEED_OFFSET + seed + i
        assert ep.attrs["source_index"] == index
        assert ep.attrs["driven_by"] == str(MODEL)
        assert ep.actions is None and 1 <= len(ep) <= 8
        env = SimEnv(render=True)
        try:
            start = env.reset(sample_scenario("pick", "test", index)).state
        finally:
            env.close()
        np.testing.assert_allclose(ep.state[0], start, atol=1e-6)
        # The policy moved the arm, and the frames carry the block's marker and mask.
        assert np.abs(ep.state[-1, :7] - ep.state[0, :7]).max() > 0.01
        assert np.isfinite(ep.markers[0]).all() and ep.static_mask[0].any()


COMMON = ["--threads", "1", "--no-progress", "--batch", "4"]


@pytest.fixture(scope="module")
def trained_without_rollouts(rollout_data: Path, tmp_path_factory) -> Path:
    """A civil checkpoint of the demonstrations and the expert's 2 play episodes only."""
    from civil.trainer.cli import main

    first = tmp_path_factory.mktemp("trained") / "civil.pt"
    argv = [str(rollout_data), "--method", "civil", "--demos", "6", "--play", "2", "--epochs", "1"]
    lean = ["--phase2-epochs", "1", "--no-precise-norm", "--phase1-play-frames", "0"]
    assert main([*argv, *lean, *COMMON, "--out", str(first)]) == 0
    return first


def test_phase2_trains_on_the_rollouts_with_play(
    rollout_data: Path, trained_without_rollouts: Path, tmp_path: Path
) -> None:
    from civil.trainer.checkpoint import load_checkpoint
    from civil.trainer.cli import main

    first, common = trained_without_rollouts, COMMON
    again = tmp_path / "civil-rollouts.pt"
    argv = [str(rollout_data), "--phase2-from", str(first), "--play", "4", "--phase2-epochs", "1"]
    assert main([*argv, *common, "--out", str(again)]) == 0
    ck = load_checkpoint(again)
    assert ck.config.play == 4 and ck.meta["play_episodes"] == 4
    assert ck.meta["phase1"]["play_episodes"] == 2


def test_play_without_demos_or_phase2_from_is_refused(tiny_pick_dataset: Path, tmp_path, capsys):
    from civil.trainer.cli import main

    out = tmp_path / "m.pt"
    assert main([str(tiny_pick_dataset), "--play", "2", "--out", str(out)]) == 2
    assert "--play goes with --demos or --phase2-from" in capsys.readouterr().err
    assert not out.exists()


def test_an_existing_out_is_refused_and_left_alone(onpolicy_play, tiny_pick_dataset, capsys):
    with pytest.raises(SystemExit):
        onpolicy_play.main([str(MODEL), str(tiny_pick_dataset), "--out", str(tiny_pick_dataset)])
    assert "exists; choose another --out" in capsys.readouterr().err
    with Dataset(tiny_pick_dataset) as ds:
        assert len(ds.names()) == 6


def test_feature_error_reports_the_rollouts_apart(
    feature_error, rollout_data: Path, trained_without_rollouts: Path, capsys
) -> None:
    import json

    assert feature_error.driven_play(rollout_data, 4) == [False, False, True, True]
    with Dataset(rollout_data) as ds:
        lengths = [len(ds.episode(n, play=True)) for n in ds.names(play=True)]
    argv = [str(trained_without_rollouts), str(rollout_data), "--json"]
    assert feature_error.main(argv) == 0  # the checkpoint's 2 play episodes: the expert's
    assert "rollouts" not in json.loads(capsys.readouterr().out)["splits"]
    assert feature_error.main([*argv, "--play", "-1"]) == 0
    splits = json.loads(capsys.readouterr().out)["splits"]
    assert splits["play"]["frames"] == sum(lengths[:2])
    assert splits["rollouts"]["frames"] == sum(lengths[2:])
    assert np.isfinite(splits["rollouts"]["c_lambda_median_mm"])
