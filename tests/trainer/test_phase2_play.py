"""civil-train --phase2-from --play: phase 2 trained on more play than phase 1 saw."""

from __future__ import annotations

from pathlib import Path

# One cached shift per frame: phase 2 encodes its targets once per shift.
COMMON = ["--threads", "1", "--no-progress", "--set", "train.feature_shifts=1"]


def test_phase2_trains_on_more_play_than_phase1(tiny_pick_dataset: Path, tmp_path: Path) -> None:
    from civil.trainer.checkpoint import load_checkpoint
    from civil.trainer.cli import main

    data = str(tiny_pick_dataset)  # 6 demonstrations, 2 play episodes
    first = tmp_path / "civil.pt"
    argv = [data, "--method", "civil", "--demos", "6", "--play", "1", "--epochs", "1"]
    lean = ["--phase2-epochs", "1", "--set", "train.precise_norm=false"]
    lean += ["--set", "train.phase1_play_frames=0"]
    assert main([*argv, *lean, *COMMON, "--out", str(first)]) == 0
    again = tmp_path / "civil-play2.pt"
    argv = [data, "--phase2-from", str(first), "--play", "2", "--phase2-epochs", "1"]
    assert main([*argv, *COMMON, "--out", str(again)]) == 0
    ck = load_checkpoint(again)
    assert ck.config.play == 2 and ck.meta["play_episodes"] == 2
    assert ck.meta["phase1"]["play_episodes"] == 1


def test_play_without_demos_or_phase2_from_is_refused(tiny_pick_dataset: Path, tmp_path, capsys):
    from civil.trainer.cli import main

    out = tmp_path / "m.pt"
    assert main([str(tiny_pick_dataset), "--play", "2", "--out", str(out)]) == 2
    assert "--play goes with --demos or --phase2-from" in capsys.readouterr().err
    assert not out.exists()
