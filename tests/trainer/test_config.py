"""The training config: the named recipes, ``--set section.field=value``, the retired
settings of older configs, and the command line that reaches them."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from civil.trainer.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from civil.trainer.cli import build_parser, phase2_recipe, recipe
from civil.trainer.config import (
    ModelConfig,
    RetiredSettingError,
    TrainConfig,
    preset,
    settable,
    with_settings,
)
from civil.trainer.model import CivilModel

# What an older checkpoint's config held for the options that have since been retired,
# each at the value the code kept.
OLD_MODEL = {
    "pooled": True,
    "explicit_from_keypoints": True,
    "action_space": "cartesian",
    "relative_markers": True,
    "marker_tokens": False,
    "readout": "mean",
    "select_mixture": True,
    "grasp_point": True,
}
OLD_TRAIN = {
    "causal_loss": "mse",
    "phase2_policy_weight": 0.0,
    "phase2_select": "action",
    "route_by_label": False,
}


def test_the_fast_preset_is_its_recipe() -> None:
    for method in ("civil", "explicit", "bc", "implicit"):
        cfg = preset("fast", method)
        assert (cfg.epochs, cfg.encoder_epochs, cfg.phase2_epochs) == (70, 30, 10)
        assert cfg.lr_schedule == "cosine" and cfg.model.cnn_strides == (2, 2, 1, 1)
        assert (cfg.model.static_size, cfg.model.ego_size, cfg.shift_px) == ((96, 96), (64, 64), 1)
        assert cfg.policy_epochs == 40 and cfg.feature_shifts == 8
        assert cfg.first_window_weight == 0.0  # by the data: 10 where they mark two or more
        markers = method in ("civil", "explicit")
        assert cfg.model.marker_select == markers
        assert cfg.select_target_weight == (1.0 if markers else 0.0)
    assert preset("paper", "civil").encoder_epochs == 0  # every epoch end to end
    assert preset("paper", "civil").policy_epochs == 0


def test_with_settings_reads_each_kind_of_field_and_names_the_recipe_custom() -> None:
    base = preset("fast", "civil")
    cfg = with_settings(
        base,
        [
            "train.bf16=false",
            "train.batch_windows=16",
            "train.lr=3e-4",
            "train.encoder_epochs=20",  # the preset has 30
            "model.static_size=(48, 48)",
            "model.cnn_channels=16,32",
            "model.cnn_strides=[2, 2]",
            "model.marker_select=yes",
        ],
    )
    assert cfg.bf16 is False and cfg.batch_windows == 16 and isinstance(cfg.batch_windows, int)
    assert cfg.lr == 3e-4 and isinstance(cfg.lr, float) and cfg.encoder_epochs == 20
    assert cfg.model.static_size == (48, 48) and isinstance(cfg.model.static_size, tuple)
    assert cfg.model.cnn_channels == (16, 32) and cfg.model.cnn_strides == (2, 2)
    assert cfg.model.marker_select is True
    assert cfg.preset == "custom" and base.preset == "fast"  # the recipe is left as it was
    assert (cfg.method, cfg.epochs, cfg.model.ego_size) == (
        "civil",
        base.epochs,
        base.model.ego_size,
    )
    for text, value in (("1", True), ("On", True), ("no", False), ("FALSE", False)):
        assert with_settings(base, [f"train.precise_norm={text}"]).precise_norm is value
    # Nothing changed, nothing to rename: the recipe's own value, or no setting at all.
    assert with_settings(base, [f"train.lr={base.lr}"]) == base
    assert with_settings(base, []) is base
    assert "encoder_epochs" in settable()["train"] and "select_gain" in settable()["model"]
    assert not {"model", "method", "preset"} & set(settable()["train"])


def test_with_settings_refuses_what_it_cannot_read_naming_the_setting() -> None:
    base = preset("fast", "civil")
    for item, message in (
        ("train.nope=1", "--set train.nope: no such setting; train has "),
        ("model.pooled=true", "--set model.pooled: no such setting; model has "),
        ("train.method=bc", "--set train.method: no such setting"),
        ("train.preset=paper", "--set train.preset: no such setting"),
        ("optim.lr=1", "expected section.field=value"),
        ("train.lr", "expected section.field=value"),
        ("lr=1", "expected section.field=value"),
        ("train.batch_windows=many", "--set train.batch_windows: cannot read 'many'"),
        ("train.batch_windows=1.5", "--set train.batch_windows: cannot read '1.5'"),
        ("train.lr=fast", "--set train.lr: cannot read 'fast'"),
        ("train.bf16=maybe", "--set train.bf16: expected true or false, got 'maybe'"),
        ("model.static_size=a,b", "--set model.static_size: cannot read 'a,b'"),
    ):
        with pytest.raises(ValueError) as err:
            with_settings(base, [item])
        assert message in str(err.value) and "\n" not in str(err.value), (item, err.value)
    with pytest.raises(ValueError) as err:  # the valid ones are named
        with_settings(base, ["train.encoder_epoch=3"])
    assert "encoder_epochs" in str(err.value) and "batch_windows" in str(err.value)
    with pytest.raises(ValueError) as err:
        with_settings(base, ["model.gate=true"])
    assert "marker_select" in str(err.value) and "select_gain" in str(err.value)


def test_with_settings_validates_the_config_as_a_whole() -> None:
    base = with_settings(preset("fast", "civil"), ["train.encoder_epochs=15"])  # the gate taught
    with pytest.raises(ValueError, match=r"TrainConfig\.encoder_epochs \(200\) must be at most"):
        with_settings(base, ["train.encoder_epochs=200"])
    with pytest.raises(ValueError, match=r"encoder_epochs \(15\) must be at most epochs \(10\)"):
        with_settings(base, ["train.epochs=10"])  # the 15 encoder epochs stay
    short = with_settings(base, ["train.epochs=10", "train.encoder_epochs=5"])  # together: fine
    assert (short.epochs, short.encoder_epochs, short.policy_epochs) == (10, 5, 5)
    # Across the sections: the gate's teacher (train) needs the gate (model).
    with pytest.raises(ValueError, match=r"it needs model\.marker_select"):
        with_settings(base, ["model.marker_select=false"])
    off = with_settings(base, ["model.marker_select=false", "train.select_target_weight=0"])
    assert not off.model.marker_select and off.select_target_weight == 0.0
    with pytest.raises(ValueError, match=r"ModelConfig\.token_dim \(130\) must divide"):
        with_settings(base, ["model.token_dim=130"])
    with pytest.raises(ValueError, match=r"TrainConfig\.device must be one of"):
        with_settings(base, ["train.device=tpu"])
    with pytest.raises(ValueError, match=r"TrainConfig\.feature_shifts must be a positive"):
        with_settings(base, ["train.feature_shifts=0"])


def _old_style(cfg: TrainConfig) -> dict:
    """``cfg`` as a checkpoint from before the research switches were retired kept it:
    each retired setting at its kept value, none of the settings that came after."""
    d = cfg.to_dict()
    for key in ("encoder_epochs", "feature_shifts", "device"):
        del d[key]
    del d["model"]["select_gain"]
    d["model"].update(OLD_MODEL)
    d.update(OLD_TRAIN)
    return d


def test_an_old_config_with_the_kept_settings_loads() -> None:
    # saved before the cached-feature epochs: every epoch end to end, 4 shifts
    cfg = preset("fast", "civil", marker_dim=12, encoder_epochs=0, feature_shifts=4)
    loaded = TrainConfig.from_dict(_old_style(cfg))
    assert loaded == replace(cfg, device="cpu")  # saved before the setting: trained on a CPU
    assert loaded.model.select_gain == ModelConfig().select_gain
    assert loaded.encoder_epochs == 0 and loaded.policy_epochs == 0  # every epoch end to end
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg  # this version's own


@pytest.mark.parametrize(
    ("section", "key", "value"),
    [
        ("model", "action_space", "joint"),
        ("model", "marker_tokens", True),
        ("model", "readout", "query"),
        ("model", "relative_markers", False),
        ("model", "grasp_point", False),
        ("train", "causal_loss", "standardised"),
        ("train", "phase2_policy_weight", 0.5),
        ("train", "route_by_label", True),
        ("train", "causal_policy_epochs", 20),
        ("model", "static_token_dropout", 0.5),
        ("model", "absolute_inputs", False),
    ],
)
def test_an_old_config_with_a_retired_option_is_refused_by_name(
    section: str, key: str, value: object
) -> None:
    d = _old_style(preset("fast", "civil", marker_dim=12, encoder_epochs=0))
    (d["model"] if section == "model" else d)[key] = value
    with pytest.raises(RetiredSettingError) as err:
        TrainConfig.from_dict(d)
    assert f"{section}.{key}={value!r}" in str(err.value) and "\n" not in str(err.value)
    assert isinstance(err.value, ValueError)


def test_a_config_of_the_round_that_had_phase_3_loads_where_it_was_off() -> None:
    d = preset("fast", "civil").to_dict()
    assert TrainConfig.from_dict({**d, "causal_policy_epochs": 0}) == preset("fast", "civil")
    with pytest.raises(RetiredSettingError, match="tag research-r34"):
        TrainConfig.from_dict({**d, "causal_policy_epochs": 20})


def test_a_config_of_the_round_that_had_static_token_dropout_loads_where_it_was_off() -> None:
    d = preset("fast", "civil").to_dict()
    d["model"] = {**d["model"], "static_token_dropout": 0.0}
    assert TrainConfig.from_dict(d) == preset("fast", "civil")
    d["model"]["static_token_dropout"] = 0.5
    with pytest.raises(RetiredSettingError, match="tag research-r35"):
        TrainConfig.from_dict(d)


def test_the_blend_gate_of_an_old_config_is_refused() -> None:
    d = _old_style(preset("fast", "civil", marker_dim=12, encoder_epochs=0))
    d["model"]["select_mixture"] = False  # marker_select's blend, not the mixture
    with pytest.raises(RetiredSettingError, match="select_mixture off"):
        TrainConfig.from_dict(d)
    ungated = _old_style(preset("fast", "bc", encoder_epochs=0))
    ungated["model"]["select_mixture"] = False  # no gate: nothing the setting changed
    assert not TrainConfig.from_dict(ungated).model.marker_select


def _saved(path: Path, cfg: TrainConfig) -> Path:
    torch.manual_seed(0)
    model = CivilModel(cfg.model, with_causal=cfg.switches.phase2).eval()
    save_checkpoint(path, model, cfg, {"task": "pick"}, {"epoch": []})
    return path


def _with_config(path: Path, config: dict) -> None:
    blob = torch.load(path, map_location="cpu", weights_only=True)
    blob["config_json"] = json.dumps(config)
    torch.save(blob, path)


def test_an_old_checkpoint_loads_or_is_refused_in_one_line(tmp_path: Path) -> None:
    cfg = preset("fast", "civil", static_size=(48, 48), ego_size=(32, 32), encoder_epochs=0)
    path = _saved(tmp_path / "old.pt", cfg)
    _with_config(path, _old_style(cfg))
    ck = load_checkpoint(path)  # the kept settings: this version's model, weights and all
    assert ck.config.model == cfg.model and ck.config.device == "cpu"
    static = torch.randint(0, 255, (2, 48, 48, 3), dtype=torch.uint8)
    ego = torch.randint(0, 255, (2, 32, 32, 3), dtype=torch.uint8)
    fresh = _saved(tmp_path / "fresh.pt", cfg)
    with torch.no_grad():
        for a, b in zip(
            ck.model.run_encoders()(static, ego),
            load_checkpoint(fresh).model.run_encoders()(static, ego),
            strict=True,
        ):
            torch.testing.assert_close(a, b)
    for section, key, value in (
        ("model", "action_space", "joint"),
        ("model", "marker_tokens", True),
        ("train", "causal_loss", "standardised"),
    ):
        old = _old_style(cfg)
        (old["model"] if section == "model" else old)[key] = value
        _with_config(path, old)
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path)
        message = str(err.value)
        assert "\n" not in message and f"{section}.{key}={value!r}" in message, message
        assert str(path) in message and "civil-checkpoint 3" in message
    old = _old_style(cfg)
    del old["model"]["pooled"]  # saved before the pooled features: trained without them
    _with_config(path, old)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value) and "model.pooled" in str(err.value)


def _args(*argv: str):
    return build_parser().parse_args(["data.hdf5", "--out", "m.pt", *argv])


def test_the_command_line_reaches_the_config_through_set() -> None:
    cfg = recipe(
        _args(
            "--set",
            "train.bf16=false",
            "--set",
            "train.batch_windows=8",
            "--set",
            "train.chunk=2",
            "--set",
            "model.history=2",
            "--device",
            "cpu",
            "--seed",
            "4",
        )
    )
    assert (cfg.bf16, cfg.batch_windows, cfg.chunk, cfg.model.history) == (False, 8, 2, 2)
    assert (cfg.device, cfg.seed, cfg.preset) == ("cpu", 4, "custom")
    plain = recipe(_args("--method", "bc"))
    assert plain == preset("fast", "bc") and plain.preset == "fast"
    assert recipe(_args("--device", "cuda")).device == "cuda"
    # --epochs scales the recipe's phase-2 epochs and its encoder epochs with it (the fast
    # recipe's 70: 30 end to end, 10 of phase 2)
    scaled = recipe(_args("--epochs", "20"))
    assert (scaled.epochs, scaled.encoder_epochs, scaled.phase2_epochs) == (20, 9, 3)
    assert recipe(_args("--epochs", "1")).phase2_epochs == 1
    for retired in (["--no-bf16"], ["--batch", "4"], ["--chunk", "2"], ["--pooled"]):
        with pytest.raises(SystemExit):
            _args(*retired)


def test_phase2_from_may_change_only_what_phase2_uses() -> None:
    trained = preset("fast", "civil", seed=3)
    ok = phase2_recipe(
        _args(
            "--phase2-from",
            "m0.pt",
            "--phase2-epochs",
            "3",
            "--threads",
            "1",
            "--device",
            "cpu",
            "--seed",
            "3",
            "--play",
            "2",
            "--resume",
            "--set",
            "train.batch_windows=16",
            "--set",
            "train.feature_shifts=2",
            "--set",
            "train.bf16=false",
            "--set",
            "train.phase2_epochs=4",
        ),
        trained,
    )
    assert (ok.phase2_epochs, ok.threads, ok.device, ok.play) == (4, 1, "cpu", 2)
    assert (ok.batch_windows, ok.feature_shifts, ok.bf16) == (16, 2, False)
    assert ok.preset == "custom" and ok.epochs == trained.epochs and ok.model == trained.model
    for argv, message in (
        (["--set", "train.lr=0.1"], "--set train.lr=0.1 cannot change the checkpoint's recipe"),
        (["--set", "model.history=2"], "only train.phase2_epochs, train.batch_windows"),
        (["--epochs", "5"], "--epochs cannot change it"),
        (["--method", "bc"], "--method cannot change it"),
        (["--demos", "3"], "--demos cannot change it"),
        (["--seed", "4"], "trained with --seed 3"),
    ):
        with pytest.raises(ValueError) as err:
            phase2_recipe(_args("--phase2-from", "m0.pt", *argv), trained)
        assert message in str(err.value) and "\n" not in str(err.value), err.value


def test_civil_train_help_fits_a_screen() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "civil.trainer", "--help"],
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "80"},
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert 10 < len(lines) <= 60, r.stdout
    assert "--set" in r.stdout and "--device" in r.stdout


@pytest.mark.parametrize(
    ("schedule", "expected"),
    [
        ("halving", [1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4]),
        ("cosine", [1e-3 * (1 + math.cos(math.pi * e / 6)) / 2 for e in range(6)]),
    ],
)
def test_each_learning_rate_schedule_over_a_phase(schedule: str, expected: list[float]) -> None:
    from civil.trainer.phases import _optimiser

    cfg = preset("fast", "civil", lr_schedule=schedule, lr_halving_epochs=2)
    params = [torch.nn.Parameter(torch.zeros(3))]
    opt, sched = _optimiser(params, SimpleNamespace(config=cfg), 6)
    seen = []
    for _epoch in range(6):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx(expected, rel=1e-9)
    with pytest.raises(ValueError, match="lr_schedule must be one of"):
        preset("fast", "civil", lr_schedule="linear")
