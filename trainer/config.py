"""Configs for the CIVIL model and its training, and the named recipes.

Every config is a frozen dataclass validated on construction; variants (BC, CIVIL, the
ablations) and recipes (``fast``, ``paper``) are values of these configs, never copied
code. A recipe is what a published number names: ``civil-train --preset NAME`` alone
trains it. Any other field is reached with ``--set section.field=value`` (``with_settings``),
sections ``train`` (TrainConfig) and ``model`` (ModelConfig).

docs/decisions.md says which options were tried, what decided each, and where the code of
those that lost lives (the git tag ``research-r30``).
"""

from __future__ import annotations

import math
import typing
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

METHODS = ("civil", "bc", "explicit", "implicit")
ENCODERS = ("small_cnn", "resnet18")
PRESETS = ("fast", "paper")
# The first-window weight where the data mark more than one object (TrainConfig).
CHOICE_FIRST_WINDOW_WEIGHT = 10.0
DEVICES = ("auto", "cpu", "cuda")
LR_SCHEDULES = ("halving", "cosine")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a positive number, got {value!r}"
            )


def _at_least(obj: object, bound: float, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= bound):
            raise ValueError(f"{type(obj).__name__}.{name} must be >= {bound}, got {value!r}")


@dataclass(frozen=True)
class MethodSwitches:
    """What distinguishes BC, CIVIL and the ablations. One model serves them all."""

    masked_phase1: bool  # phase-1 encoders see masked images y'
    marker_loss: bool  # L_explicit on phi_explicit
    phase2: bool  # train causal encoders on unmasked images

    @classmethod
    def of(cls, method: str) -> MethodSwitches:
        table = {
            "civil": cls(masked_phase1=True, marker_loss=True, phase2=True),
            "bc": cls(masked_phase1=False, marker_loss=False, phase2=False),
            "explicit": cls(masked_phase1=False, marker_loss=True, phase2=False),
            "implicit": cls(masked_phase1=True, marker_loss=False, phase2=True),
        }
        if method not in table:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        return table[method]


# Settings of earlier checkpoints that the code no longer has (docs/decisions.md): a saved
# config that holds one of these at the value shown loads, the kept behaviour; at any other
# value it is refused with the setting's name.
_RETIRED_MODEL = {
    "pooled": True,
    "explicit_from_keypoints": True,
    "grasp_point": True,
    "action_space": "cartesian",
    "relative_markers": True,
    "marker_tokens": False,
    "readout": "mean",
    "select_mixture": None,  # True (the gate's one way) or False without the gate
    # the policy's static implicit token left out of training windows (35th round; 0: never)
    "static_token_dropout": 0.0,
    # the policy without positions in the table's plane (35th round; True: with them)
    "absolute_inputs": True,
}
_RETIRED_TRAIN = {
    "causal_loss": "mse",
    "phase2_policy_weight": 0.0,
    "phase2_select": "action",
    "route_by_label": False,
    # phase 3, the policy's epochs on the causal encoders' features (34th round; 0: none)
    "causal_policy_epochs": 0,
}
# Where a retired setting's code is kept, where not under research-r30.
_RETIRED_TAG = {
    "causal_policy_epochs": "research-r34",
    "static_token_dropout": "research-r35",
    "absolute_inputs": "research-r35",
}


class RetiredSettingError(ValueError):
    """A saved config that asks for an option the code no longer has."""


def _drop_retired(
    d: dict[str, Any], retired: dict[str, Any], section: str, saved_before: bool
) -> dict[str, Any]:
    """``d`` without the retired settings, refused where one holds what the code no longer
    has; ``saved_before``: a config saved before they were retired, which must then hold
    the structure this version has (a model from before the pooled features does not)."""
    d = dict(d)
    for key, kept in retired.items():
        if key not in d:
            if saved_before and key in ("pooled", "explicit_from_keypoints"):
                raise RetiredSettingError(
                    f"a model saved before {section}.{key} existed (trained without it); "
                    "this version only has the structure with it (docs/decisions.md)"
                )
            continue
        value = d.pop(key)
        if key == "select_mixture":
            if not value and d.get("marker_select"):
                raise RetiredSettingError(
                    "a model with marker_select's blend gate (select_mixture off), an option "
                    "this version no longer has (docs/decisions.md; tag research-r30)"
                )
        elif value != kept:
            raise RetiredSettingError(
                f"a model trained with {section}.{key}={value!r}, an option this version no "
                f"longer has (docs/decisions.md; tag {_RETIRED_TAG.get(key, 'research-r30')})"
            )
    return d


@dataclass(frozen=True)
class ModelConfig:
    """Network shapes. Image sizes are what the encoders see after resizing inside the model.

    The structure is fixed (docs/decisions.md): the small CNN's head also sees the
    batch-normalised global average of its last feature map, while the explicit features
    come from the keypoints alone; the state token sees the grasp point (forward
    kinematics); the explicit token sees each marked object relative to it; the action
    network predicts the grasp point's twist, which resolved-rate control inside the model
    turns into joint velocities.
    """

    encoder: str = "small_cnn"
    static_size: tuple[int, int] = (96, 96)  # (H, W) the static encoder works at
    ego_size: tuple[int, int] = (64, 64)
    marker_dim: int = 6  # d_b = dimension of phi_explicit (6 numbers per marker)
    static_implicit_dim: int = 32  # dimension of phi_implicit from the static camera
    ego_dim: int = 32  # dimension of the ego camera's (implicit) features
    state_dim: int = 8
    action_dim: int = 8
    token_dim: int = 128
    heads: int = 4
    layers: int = 2
    history: int = 4  # k: the policy sees k+1 timesteps
    action_hidden: int = 256
    dropout: float = 0.1
    cnn_channels: tuple[int, ...] = (32, 64, 64, 64)
    cnn_strides: tuple[int, ...] = (2, 1, 2, 1)  # keypoint maps at 1/4 of the input size
    keypoints: int = 32  # spatial-softmax keypoints of the small CNN
    # The explicit token holds one marker's reading and relative position, chosen by a gate
    # (a softmax over the markers computed from the step's implicit features) trained as a
    # mixture of experts: each marker's row alone through the policy, each one's squared
    # error weighed by the gate; at run time the row of the largest weight. With one marker
    # there is nothing to choose: no gate, the plain token (``gated``).
    marker_select: bool = False
    # The gate's logits are this times a linear map: Adam moves a weight by about the
    # learning rate a step, so without a gain 1000 steps at 1e-3 leave a gate on a +-1 light
    # at about 0.7 / 0.3. On stack's ceiling the gate put 0.81-0.93 on the target at 10 and
    # 0.92-0.94 at 30 (docs/decisions.md).
    select_gain: float = 30.0

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ValueError(f"ModelConfig.encoder must be one of {ENCODERS}, got {self.encoder!r}")
        for name in ("static_size", "ego_size"):
            size = getattr(self, name)
            if len(size) != 2 or min(size) < 32:
                raise ValueError(
                    f"ModelConfig.{name} must be (H, W) of at least 32 px, got {size!r}"
                )
        _positive(self, "marker_dim", "static_implicit_dim", "ego_dim", "state_dim", "action_dim")
        _positive(self, "token_dim", "heads", "layers", "action_hidden", "keypoints")
        _positive(self, "select_gain")
        if self.token_dim % self.heads:
            raise ValueError(
                f"ModelConfig.token_dim ({self.token_dim}) must divide by heads ({self.heads})"
            )
        if len(self.cnn_strides) != len(self.cnn_channels) or any(
            s not in (1, 2) for s in self.cnn_strides
        ):
            raise ValueError(
                f"ModelConfig.cnn_strides must be 1 or 2 per layer of cnn_channels, got {self.cnn_strides}"
            )
        if self.marker_dim % 6:
            raise ValueError(
                f"ModelConfig.marker_dim must be 6 numbers per marker, got {self.marker_dim}"
            )
        if self.history < 0:
            raise ValueError(f"ModelConfig.history must be >= 0, got {self.history}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")

    @property
    def window(self) -> int:
        return self.history + 1

    @property
    def markers(self) -> int:
        return self.marker_dim // 6

    @property
    def state_token_dim(self) -> int:
        return self.state_dim + 3  # and the grasp point

    @property
    def explicit_input_dim(self) -> int:
        """The policy's explicit input per step: phi_explicit, then the relative positions."""
        return self.marker_dim + 3 * self.markers

    @property
    def gated(self) -> bool:
        """Whether the policy has marker_select's gate: asked for, and a choice to make."""
        return self.marker_select and self.markers > 1

    @property
    def explicit_token_dim(self) -> int:
        """What the explicit token embeds: all of the explicit input, or one marker's."""
        return self.explicit_input_dim // self.markers if self.gated else self.explicit_input_dim

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        # select_gain came with the retirement: a config without it was saved before.
        d = _drop_retired(d, _RETIRED_MODEL, "model", "select_gain" not in d)
        for key in ("static_size", "ego_size", "cnn_channels", "cnn_strides"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


@dataclass(frozen=True)
class TrainConfig:
    method: str = "civil"
    preset: str = "fast"  # the recipe this config is (or "custom" when a setting changed it)
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 100  # phase 1
    # Of phase 1's epochs, how many train the encoders end to end with the policy. After
    # them the encoders are frozen, every demonstration frame is encoded once per cached
    # shift (``feature_shifts``), and the policy trains on those features: a step without
    # any image. 0: every epoch end to end.
    encoder_epochs: int = 0
    feature_shifts: int = 4  # random shifts cached per frame for the policy's epochs
    phase2_epochs: int = 20
    batch_windows: int = 32  # windows (phase 1) or frames (phase 2) per batch
    # Consecutive windows of one demonstration per chunk (frames are encoded once per chunk),
    # so a batch shows batch_windows / chunk demonstrations.
    chunk: int = 4
    lr: float = 1e-3
    # "halving": halve the learning rate every ``lr_halving_epochs`` epochs (0: never);
    # "cosine": from ``lr`` down to zero over each phase's epochs, on a cosine.
    lr_schedule: str = "halving"
    lr_halving_epochs: int = 20
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    seed: int = 0
    # bfloat16 autocast where the hardware computes it natively (CUDA, or a CPU with
    # AVX-512 or AMX); the trainer turns it off elsewhere and the checkpoint records which.
    bf16: bool = True
    device: str = "auto"  # auto: CUDA where there is one
    # Random-shift augmentation of the camera images (phase 1 and 2), in pixels of the
    # encoders' input (images are resized to it once, when the training loads them).
    shift_px: int = 1
    threads: int = 0  # torch threads (0: leave torch's default)
    # The policy reads phi_explicit without shaping it: L_policy's gradient stops at the
    # explicit features, which only L_explicit trains (False: the paper's joint gradient).
    detach_explicit: bool = True
    demos: int = 0  # train on the first this many demonstrations (0: all)
    play: int = -1  # and the first this many play episodes (-1: all)
    # Weight in L_policy (and in the validation objective) of each demonstration's first
    # window; the others weigh 1. At the first step the robot stands in its home pose in
    # every demonstration, so only the images say where to go. 0: by the data, settled
    # when the training loads them (the trained config records the number):
    # CHOICE_FIRST_WINDOW_WEIGHT where they mark more than one object (the first step is
    # the choice between them), 1 where they mark one.
    first_window_weight: float = 1.0
    # With ModelConfig.marker_select: add to L_policy this times the cross-entropy of the
    # gate (at each window's last step) against the marker the demonstration reached.
    # Only for the methods that train markers.
    select_target_weight: float = 0.0
    # Play frames added to each phase-1 batch for L_explicit alone (0: demonstrations only,
    # as the paper's phase 1): play covers the test distribution's whole table.
    phase1_play_frames: int = 24
    # Before a validation that chooses the kept epoch, recompute every BatchNorm's running
    # statistics over the training frames with the epoch's weights ("precise BatchNorm").
    precise_norm: bool = True

    def __post_init__(self) -> None:
        MethodSwitches.of(self.method)
        if self.preset not in (*PRESETS, "custom"):
            raise ValueError(f"TrainConfig.preset must be one of {PRESETS}, got {self.preset!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"TrainConfig.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}"
            )
        if self.device not in DEVICES:
            raise ValueError(f"TrainConfig.device must be one of {DEVICES}, got {self.device!r}")
        _positive(self, "batch_windows", "chunk", "lr", "epochs", "feature_shifts")
        _at_least(self, 0, "first_window_weight")
        _at_least(self, 0, "phase2_epochs", "encoder_epochs", "shift_px", "lr_halving_epochs")
        _at_least(self, 0, "threads", "weight_decay", "select_target_weight")
        _at_least(self, 0, "phase1_play_frames", "demos")
        _at_least(self, -1, "play")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.encoder_epochs > self.epochs:
            raise ValueError(
                f"TrainConfig.encoder_epochs ({self.encoder_epochs}) must be at most epochs "
                f"({self.epochs})"
            )
        if self.select_target_weight and not self.model.marker_select:
            raise ValueError(
                "TrainConfig.select_target_weight trains marker_select's gate; it needs "
                "model.marker_select"
            )
        if self.select_target_weight and not self.switches.marker_loss:
            raise ValueError(
                f"TrainConfig.select_target_weight learns from the markers; method {self.method} "
                "trains none"
            )

    @property
    def switches(self) -> MethodSwitches:
        return MethodSwitches.of(self.method)

    def settled_first_window_weight(self, markers: int) -> TrainConfig:
        """This config with ``first_window_weight`` 0 (by the data) settled for data that
        mark ``markers`` objects; any other weight as it is."""
        if self.first_window_weight:
            return self
        weight = CHOICE_FIRST_WINDOW_WEIGHT if markers > 1 else 1.0
        return replace(self, first_window_weight=weight)

    @property
    def policy_epochs(self) -> int:
        """Phase-1 epochs that train the policy on cached features (none: all end to end)."""
        return self.epochs - self.encoder_epochs if self.encoder_epochs else 0

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = _drop_retired(d, _RETIRED_TRAIN, "train", "encoder_epochs" not in d)
        d["model"] = ModelConfig.from_dict(d["model"])
        if "precise_norm" not in d or "phase1_play_frames" not in d:
            raise RetiredSettingError(
                "a model saved before precise BatchNorm and phase 1's play frames; this "
                "version cannot train or resume it (docs/decisions.md)"
            )
        d.setdefault("encoder_epochs", 0)  # saved before the policy's cached-feature epochs
        d.setdefault("feature_shifts", 4)
        d.setdefault("lr_schedule", "halving")  # saved before the cosine schedule
        d.setdefault("device", "cpu")
        return cls(**d)


def _fast(method: str) -> TrainConfig:
    """A small CNN at 96x96 (static) and 64x64 (ego) for a CPU, its strided convolutions
    first. Phase 1: 70 epochs on a cosine, the encoders end to end for the first 30, then
    frozen and the policy trained 40 more on their cached features (8 shifts per frame);
    phase 2: 10 epochs. The methods that train markers get the gate, taught the marker each
    demonstration reached. The first windows weigh by the data: 10 where they mark more
    than one object, 1 where they mark one (docs/decisions.md)."""
    markers = MethodSwitches.of(method).marker_loss
    return TrainConfig(
        method=method,
        preset="fast",
        model=ModelConfig(marker_select=markers, cnn_strides=(2, 2, 1, 1)),
        epochs=70,
        encoder_epochs=30,
        feature_shifts=8,
        phase2_epochs=10,
        lr_schedule="cosine",
        select_target_weight=1.0 if markers else 0.0,
        first_window_weight=0.0,
    )


def _paper(method: str) -> TrainConfig:
    """The paper's recipe: ResNet-18 at 200x200 and 84x84, 500 + 500 epochs."""
    return TrainConfig(
        method=method,
        preset="paper",
        model=ModelConfig(
            encoder="resnet18",
            static_size=(200, 200),
            ego_size=(84, 84),
            static_implicit_dim=64,
            ego_dim=64,
        ),
        epochs=500,
        phase2_epochs=500,
        batch_windows=128,
        chunk=16,  # 8 demonstrations per batch, as the fast preset's 32 / 4
        lr=1e-4,
        lr_halving_epochs=100,
        weight_decay=0.0,
        shift_px=0,
        detach_explicit=False,
        phase1_play_frames=0,  # the paper's phase 1 trains on demonstrations only
    )


RECIPES = {"fast": _fast, "paper": _paper}


def preset(name: str, method: str, **overrides: Any) -> TrainConfig:
    """The named recipe for ``method``, with ``overrides`` (fields of TrainConfig or
    ModelConfig, by name) applied as given: nothing else changes with them."""
    if name not in RECIPES:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    cfg = RECIPES[name](method)
    model_fields = {f.name for f in fields(ModelConfig)}
    model = {k: overrides.pop(k) for k in list(overrides) if k in model_fields}
    unknown = set(overrides) - {f.name for f in fields(TrainConfig)}
    if unknown:
        raise ValueError(f"no such setting: {', '.join(sorted(unknown))}")
    if model:  # with the training's, in one go: each is checked against the other
        overrides["model"] = replace(cfg.model, **model)
    return replace(cfg, **overrides) if overrides else cfg


# ---------------------------------------------------------------- --set section.field=value

_SECTIONS = {"train": TrainConfig, "model": ModelConfig}
_NOT_SETTABLE = {"train": {"model", "method", "preset"}, "model": set()}


def settable() -> dict[str, list[str]]:
    """Every field ``--set`` reaches, by section."""
    return {
        s: [f.name for f in fields(c) if f.name not in _NOT_SETTABLE[s]]
        for s, c in _SECTIONS.items()
    }


def _parse(text: str, kind: Any, key: str) -> Any:
    origin = typing.get_origin(kind)
    if origin is tuple:
        parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
        return tuple(int(p) for p in parts)
    if kind is bool:
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"--set {key}: expected true or false, got {text!r}")
    return kind(text)


def with_settings(cfg: TrainConfig, settings: list[str]) -> TrainConfig:
    """``cfg`` with each ``section.field=value`` of ``settings`` applied (sections ``train``
    and ``model``); the result is validated as a whole and named ``custom`` if anything
    changed."""
    changes: dict[str, dict[str, Any]] = {"train": {}, "model": {}}
    allowed = settable()
    for item in settings:
        key, sep, text = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or section not in _SECTIONS:
            raise ValueError(
                f"--set {item!r}: expected section.field=value, section train or model"
            )
        if name not in allowed[section]:
            raise ValueError(
                f"--set {key}: no such setting; {section} has {', '.join(allowed[section])}"
            )
        kind = typing.get_type_hints(_SECTIONS[section])[name]
        try:
            changes[section][name] = _parse(text, kind, key)
        except (TypeError, ValueError) as exc:
            if str(exc).startswith("--set"):
                raise
            raise ValueError(f"--set {key}: cannot read {text!r} as {kind}") from None
    if not changes["train"] and not changes["model"]:
        return cfg
    model = replace(cfg.model, **changes["model"])
    out = replace(cfg, model=model, **changes["train"])
    return out if out == cfg else replace(out, preset="custom")
