"""An interrupted training goes on from its last epoch and takes the steps it would have."""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import civil.trainer.train as train_module
from civil.dataset.format import Dataset
from civil.trainer.checkpoint import load_checkpoint
from civil.trainer.cli import main
from civil.trainer.data import split_episodes
from civil.trainer.state import StateError, load_state, state_path
from civil.trainer.train import TrainingError, train

from .test_train import tiny


def _datasets(f: h5py.File) -> list[str]:
    names: list[str] = []
    f.visititems(lambda n, obj: names.append(n) if isinstance(obj, h5py.Dataset) else None)
    return names


class _Stop(Exception):
    """Stands for whatever ends a training early: a signal, a crash, the session's end."""


def _stop_after(phase: int, epoch: int):
    def progress(name: str, e: int, _total: int, _losses: dict) -> None:
        if name == f"phase {phase}" and e == epoch:
            raise _Stop

    return progress


def _same_history(a: dict, b: dict) -> None:
    """Equal in every column but the wall time (NaN where a phase has no such loss)."""
    assert a.keys() == b.keys()
    for k in a.keys() - {"seconds"}:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize(
    ("epochs", "encoder_epochs", "phase2", "stop"),
    [(2, 0, 2, 0), (3, 1, 0, 1)],
    ids=["end to end, both phases", "stopped in the policy's epochs on cached features"],
)
def test_a_resumed_training_takes_the_steps_of_an_uninterrupted_one(
    tiny_pick_dataset: Path,
    tmp_path: Path,
    epochs: int,
    encoder_epochs: int,
    phase2: int,
    stop: int,
) -> None:
    cfg = tiny("civil", epochs=epochs, phase2=phase2, encoder_epochs=encoder_epochs)
    cfg = replace(cfg, bf16=False, demos=4, play=1)
    whole = train(tiny_pick_dataset, cfg)
    state = tmp_path / "model.pt.state"
    with pytest.raises(_Stop):  # stopped after phase 1's epoch ``stop``
        train(tiny_pick_dataset, cfg, progress=_stop_after(1, stop), state=state)
    s = load_state(state)
    assert (s.phase, s.epoch, s.history["epoch"]) == (1, stop, list(range(stop + 1)))
    if phase2:
        with pytest.raises(_Stop):  # went on, and stopped again after phase 2's first epoch
            train(tiny_pick_dataset, cfg, progress=_stop_after(2, 0), state=state)
        assert (load_state(state).phase, load_state(state).epoch) == (2, 0)
    resumed = train(tiny_pick_dataset, cfg, state=state)
    _same_history(resumed.history, whole.history)
    assert resumed.history["phase"] == [1] * epochs + [2] * phase2
    if encoder_epochs:  # the kept epoch is one of the policy's, after the stop
        assert np.isnan(resumed.history["val_select"][:encoder_epochs]).all()
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the seconds go on from where the state left them
    assert resumed.history["seconds"] == sorted(resumed.history["seconds"])


def test_a_state_of_another_recipe_or_damaged_is_refused(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    cfg = replace(tiny("bc", epochs=2), bf16=False, demos=4, play=1)
    state = tmp_path / "bc.pt.state"
    with pytest.raises(_Stop):
        train(tiny_pick_dataset, cfg, progress=_stop_after(1, 0), state=state)
    with pytest.raises(TrainingError, match="another recipe"):
        train(tiny_pick_dataset, replace(cfg, lr=cfg.lr / 2), state=state)
    # the same episodes with one action changed: the content is fingerprinted, not only
    # the lengths
    edited = tmp_path / "edited.hdf5"
    shutil.copy(tiny_pick_dataset, edited)
    with h5py.File(edited, "r+") as f:
        actions = [n for n in _datasets(f) if n.endswith("/actions")]
        f[actions[0]][3, 0] += 0.01
    with pytest.raises(TrainingError, match="other data or another split"):
        train(edited, cfg, state=state)
    # another thread count changes the speed, not the steps: it may go on
    more_threads = replace(cfg, threads=1)
    assert train(tiny_pick_dataset, more_threads, state=state).history["epoch"] == [0, 1]
    state.write_bytes(b"not a state")
    with pytest.raises(StateError, match="not a training state") as err:
        train(tiny_pick_dataset, cfg, state=state)
    assert "\n" not in str(err.value)
    torch.save({"format": "civil-checkpoint", "format_version": 3}, state)  # not a state
    with pytest.raises(StateError, match="not a civil training state"):
        train(tiny_pick_dataset, cfg, state=state)


def test_civil_train_resume_goes_on_and_without_it_refuses_the_state(
    tiny_pick_dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    out = tmp_path / "bc.pt"
    args = [str(tiny_pick_dataset), "--method", "bc", "--out", str(out), "--epochs", "2"]
    args += ["--demos", "4", "--set", "train.precise_norm=false"]
    args += ["--set", "train.phase1_play_frames=0", "--no-progress"]
    saves = []
    real_save = train_module.save_state

    def interrupted(path, s) -> None:  # Ctrl-C just after the first epoch's state
        real_save(path, s)
        saves.append(s.epoch)
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "save_state", interrupted)
    with pytest.raises(KeyboardInterrupt):
        main(args)
    monkeypatch.setattr(train_module, "save_state", real_save)
    state = state_path(out)
    assert saves == [0] and state.is_file() and not out.exists()
    before = state.read_bytes()
    assert main(args) == 2  # not overwritten without --resume
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--resume" in err and state.read_bytes() == before
    assert main([*args, "--resume"]) == 0
    assert "going on from" in capsys.readouterr().err
    assert not state.exists()  # the checkpoint holds it all
    assert load_checkpoint(out).history["epoch"] == [0, 1]


def test_a_validation_that_goes_non_finite_fails_the_training(
    tiny_pick_dataset: Path, tmp_path: Path
) -> None:
    """NaN actions in the validation episodes only: every training step is finite, the
    validation is not, and the training stops instead of keeping the untrained weights."""
    cfg = replace(tiny("bc", epochs=2), bf16=False, demos=4, play=1)
    _, val_eps = split_episodes(cfg.demos, cfg.val_fraction, cfg.seed)
    edited = tmp_path / "nan-val.hdf5"
    shutil.copy(tiny_pick_dataset, edited)
    with Dataset(edited) as ds:
        names = [f"data/{ds.names()[i]}/actions" for i in val_eps]
    with h5py.File(edited, "r+") as f:
        for name in names:
            f[name][...] = np.nan
    with pytest.raises(TrainingError, match=r"phase 1 validation is nan .* training diverged"):
        train(edited, cfg)
