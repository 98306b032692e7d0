"""Configs for the CIVIL model and its training, and the two presets.

Every config is a frozen dataclass validated on construction; variants (BC, CIVIL, the
ablations, fast and paper recipes) are values of these configs, never copied code.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

METHODS = ("civil", "bc", "explicit", "implicit")
ENCODERS = ("small_cnn", "resnet18")
PRESETS = ("fast", "paper")
ACTION_SPACES = ("joint", "cartesian")
READOUTS = ("mean", "query")
CAUSAL_LOSSES = ("mse", "standardised")
PHASE2_SELECTIONS = ("action", "features")


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a positive number, got {value!r}"
            )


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


@dataclass(frozen=True)
class ModelConfig:
    """Network shapes. Image sizes are what the encoders see after resizing inside the model."""

    encoder: str = "small_cnn"
    static_size: tuple[int, int] = (96, 96)  # (H, W) the static encoder works at
    ego_size: tuple[int, int] = (64, 64)
    marker_dim: int = 6  # d_b = dimension of phi_explicit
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
    # The small CNN's head also sees the batch-normalised global average of its last
    # feature map: what an object looks like, wherever it is (light's bulb, on or off),
    # which keypoint positions carry only weakly at initialisation (docs/RESULTS.md,
    # eleventh round). Checkpoints from before it have none.
    pooled: bool = True
    # ...but the explicit features (where the marked objects are) come from the keypoints
    # alone; only the implicit ones also see the pooled average. On pick (seed 0) the
    # explicit head that saw it was off by a median 60-150 mm on the frames of closed-loop
    # test rollouts, 19 mm without it (docs/RESULTS.md, fourteenth round).
    explicit_from_keypoints: bool = True
    grasp_point: bool = True  # the state token also sees the grasp point (forward kinematics)
    # What the action network predicts: joint velocities, or the grasp point's twist (the
    # paper's simulation actions) turned into joint velocities by resolved-rate control
    # inside the model. Either way the model outputs 7 joint velocities and the gripper.
    action_space: str = "cartesian"
    # The explicit token also sees each marked object's position relative to the grasp
    # point, in the robot's frame (through the static camera's pose).
    relative_markers: bool = True
    # One explicit token per marked object (its reading and relative position, one shared
    # embedding) instead of one token for all of them.
    marker_tokens: bool = False
    # What the action network reads: the mean of the last step's tokens, or a learned query
    # token of its own per step, which attends to the others like any token. With a token
    # per marker the query can attend to the one the light names.
    readout: str = "mean"
    # The explicit token holds one marker's reading and relative position: a weighted sum
    # of the markers' rows, the weights a softmax over the markers computed from the step's
    # implicit features (static and ego). Where the light names the object that matters,
    # the choice is then a gate on the markers and the position reaches the action network
    # as it would with the one marker only, rather than a routing the MLPs must learn.
    # With one marker there is nothing to choose: no gate, the plain token (``gated``).
    marker_select: bool = False
    # How marker_select's gate learns. Off: the blend above, in training and at run time.
    # On: a mixture of experts over the markers. Training runs the policy on each marker's
    # row alone and weighs each one's squared error by the gate (at the window's last step),
    # so the gate moves towards the marker whose row predicts the action best; at run time
    # (and in validation) the explicit token holds the row of the gate's largest weight.
    # On light's ceiling neither way found the target by itself: both settled the gate on
    # the other button, whose side mirrors the target's in the training scenes; that takes
    # TrainConfig.select_target_weight (docs/RESULTS.md, twenty-fourth round).
    select_mixture: bool = False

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
        if self.action_space not in ACTION_SPACES:
            raise ValueError(
                f"ModelConfig.action_space must be one of {ACTION_SPACES}, got {self.action_space!r}"
            )
        if self.readout not in READOUTS:
            raise ValueError(f"ModelConfig.readout must be one of {READOUTS}, got {self.readout!r}")
        if (self.relative_markers or self.marker_tokens or self.marker_select) and (
            self.marker_dim % 6
        ):
            raise ValueError(
                f"ModelConfig.relative_markers, marker_tokens and marker_select need 6 numbers "
                f"per marker, marker_dim is {self.marker_dim}"
            )
        if self.select_mixture and not self.marker_select:
            raise ValueError("ModelConfig.select_mixture is how marker_select learns; it needs it")
        if self.marker_tokens and self.marker_select:
            raise ValueError(
                "ModelConfig.marker_tokens and marker_select are two structures; choose one"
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
        return self.state_dim + (3 if self.grasp_point else 0)

    @property
    def explicit_input_dim(self) -> int:
        """The policy's explicit input per step: phi_explicit, then the relative positions."""
        return self.marker_dim + (3 * self.markers if self.relative_markers else 0)

    @property
    def gated(self) -> bool:
        """Whether the policy has marker_select's gate: asked for, and a choice to make."""
        return self.marker_select and self.markers > 1

    @property
    def explicit_token_dim(self) -> int:
        """What one explicit token embeds: all of the explicit input, or one marker's."""
        if self.gated:
            return self.explicit_input_dim // self.markers
        return self.explicit_input_dim // self.explicit_tokens

    @property
    def explicit_tokens(self) -> int:
        return self.markers if self.marker_tokens else 1

    @property
    def policy_out_dim(self) -> int:
        """What the action network predicts: the action, or a twist (6) and the gripper."""
        return 7 if self.action_space == "cartesian" else self.action_dim

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        for key in ("static_size", "ego_size", "cnn_channels", "cnn_strides"):
            if key in d:
                d[key] = tuple(d[key])
        d.setdefault("pooled", False)  # saved before the pooled features existed
        d.setdefault("explicit_from_keypoints", False)  # and before their split head
        return cls(**d)


@dataclass(frozen=True)
class TrainConfig:
    method: str = "civil"
    preset: str = "fast"
    model: ModelConfig = field(default_factory=ModelConfig)
    # Phase 1. At 50, pick's CIVIL of seed 0 had 0.50 and its first windows' validation
    # MSE was 1.19; at 100, 0.64 and 0.13, and two of three seeds kept an epoch past 90
    # (docs/RESULTS.md, fifteenth round). The learning rate halves every 20 epochs.
    epochs: int = 100
    # Phase 2 converged within 6 epochs on 40 pick demos (docs/RESULTS.md); scaled with
    # phase 1 as ``civil-train --epochs`` scales it.
    phase2_epochs: int = 20
    # Windows (phase 1) or frames (phase 2) per batch. 40 demonstrations are ~1500 frames:
    # at 128 phase 2 got 24 steps an epoch and its causal encoders missed the block by
    # 54 mm (median); at 32, 9 mm, in the same time (docs/RESULTS.md).
    batch_windows: int = 32
    # Consecutive windows of one demonstration per chunk (frames are encoded once per chunk),
    # so a batch shows batch_windows / chunk demonstrations. With 2 (chunks of 16), phase 1's
    # explicit features stayed 42 mm from light's two buttons on their own training frames;
    # with 8, 10 mm, at 1.5x the time per step (docs/RESULTS.md, seventh round).
    chunk: int = 4
    lr: float = 1e-3
    lr_halving_epochs: int = 20  # halve the learning rate every this many epochs (0: never)
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    seed: int = 0
    # bfloat16 autocast and channels_last convolutions where the CPU has native bfloat16
    # (AVX-512, AMX); float32 where it would be emulated: a fast step at a ninth of the speed.
    bf16: bool = True
    shift_px: int = 2  # random-shift augmentation of the camera images, px (phase 1 and 2)
    threads: int = 0  # torch threads (0: leave torch's default)
    # The policy reads phi_explicit without shaping it: L_policy's gradient stops at the
    # explicit features, which only L_explicit trains (False: the paper's joint gradient).
    # With the joint gradient the policy bent them into more implicit features and failed
    # when given the true block pose; detached, pick rose from 0.54 to 0.76 on seed 0 (seed 1:
    # 0.38, the spread over seeds is large; RESULTS.md).
    detach_explicit: bool = True
    demos: int = 0  # train on the first this many demonstrations (0: all)
    play: int = -1  # and the first this many play episodes (-1: all)
    # L_causal as the paper writes it ("mse": every feature's squared error alike), or
    # "standardised": each feature's divided by its variance under f_psi, so that one that
    # varies little, such as the few pixels of a bulb, is not given up (RESULTS.md).
    causal_loss: str = "mse"
    # Weight of L_match in phase 2 (0: the paper's phase 2): the frozen policy's output on
    # the causal features of y against its output on f_psi's of y', on demonstration windows.
    # At 10 the causal encoders' validation action MSE came to f_psi's, but success on the
    # test split did not follow (pick 42 + 18, light 3 of 50, against 38 + 19 and 9 with
    # the paper's phase 2; RESULTS.md): an option, off in both presets.
    phase2_policy_weight: float = 0.0
    # How phase 2 chooses its epoch. "action": the validation action MSE through the causal
    # encoders, as phase 1 chooses. "features": what phase 2 trains (L_causal + L_explicit)
    # on the validation demonstrations' frames. The action MSE of 4 validation demos
    # swings by 2x between epochs; by it, pick's seed 0 kept phase 2's third epoch, whose
    # causal encoders missed the block by 16.5 mm (median, training frames) against 8.5-8.7
    # on the seeds that kept a later one. With "features" the three seeds kept (nearly) the
    # last epoch, and their mean success on unseen regions stayed 0.70: seed 0 lost 0.08,
    # seed 1 gained 0.11 (RESULTS.md, seventeenth round).
    phase2_select: str = "action"
    # Weight in L_policy of each demonstration's first window (the others weigh 1), for
    # every method alike. At the first step the robot stands in its home pose in every
    # demonstration, so only the images say where to go; from the second step on the
    # hand's own motion says it, and a policy fits every later window without reading the
    # images. On light, at weight 1, the first step stayed at chance after 150 epochs
    # (RESULTS.md, tenth round).
    first_window_weight: float = 1.0
    # With ModelConfig.marker_select: add to L_policy this times the cross-entropy of the
    # gate (at each window's last step) against the marker the demonstration reached, the
    # marked object the grasp point came closest to (from the markers and the robot's
    # kinematics, which every demonstration records). Left to itself, the gate on light's
    # ceiling settled on the other button, whose side mirrors the target's in the training
    # scenes, blend or mixture; with this at 1 the ceiling reached 30/30 test scenes
    # (RESULTS.md, twenty-fourth round). Only for the methods that train markers.
    select_target_weight: float = 0.0
    # With select_mixture and select_target_weight: in phase 1, each window's L_policy is
    # the error of the reached marker's expert alone, not the gate's mix of the experts,
    # so the other marker's expert never trains on a window whose action is not its own;
    # the gate learns from the cross-entropy alone. On stack's ceiling test scenes went
    # from 22/30 and 23/30 (seeds 0, 1) to 26/30 on both, one short of only the target
    # marked (RESULTS.md, twenty-eighth round). Windows without a reached marker keep the mix.
    route_by_label: bool = False
    # Play frames added to each phase-1 batch for L_explicit alone (0: phase 1 trains on
    # demonstrations only, as the paper's, and the paper preset). Play is recorded over the
    # test distribution's whole table; with f_psi supervised on demonstration frames only,
    # it was 21-27 mm off on the policy's own rollout frames against 6.5-12 mm on the
    # demonstrations, and the causal encoders learn to copy it there (RESULTS.md,
    # eighteenth round). With 24 a batch (about 56 demonstration frames), pick's success on
    # unseen regions rose on every seed (RESULTS.md, nineteenth and twentieth rounds).
    phase1_play_frames: int = 24
    # Before each validation, recompute every BatchNorm's running statistics over the
    # training frames with the epoch's weights ("precise BatchNorm"), so that the epoch is
    # validated, kept and exported with the statistics of its own weights, not with
    # averages that lag a moving encoder. On light (pooled features, seed 0, the same
    # weights) the phase-1 validation action MSE was a median 0.51 over epochs 10-49 with
    # the running averages and 0.12 recomputed (RESULTS.md, twelfth round).
    precise_norm: bool = True

    def __post_init__(self) -> None:
        MethodSwitches.of(self.method)
        if self.preset not in (*PRESETS, "custom"):
            raise ValueError(f"TrainConfig.preset must be one of {PRESETS}, got {self.preset!r}")
        _positive(self, "batch_windows", "chunk", "lr")
        if self.epochs < 1 or self.phase2_epochs < 0:
            raise ValueError(
                f"TrainConfig.epochs must be >= 1 and phase2_epochs >= 0, got {self.epochs}, {self.phase2_epochs}"
            )
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.shift_px < 0 or self.lr_halving_epochs < 0 or self.threads < 0:
            raise ValueError("TrainConfig.shift_px, lr_halving_epochs and threads must be >= 0")
        if not (math.isfinite(self.phase2_policy_weight) and self.phase2_policy_weight >= 0):
            raise ValueError(
                f"TrainConfig.phase2_policy_weight must be >= 0, got {self.phase2_policy_weight}"
            )
        if not (math.isfinite(self.first_window_weight) and self.first_window_weight > 0):
            raise ValueError(
                f"TrainConfig.first_window_weight must be a positive number, got {self.first_window_weight}"
            )
        if not (math.isfinite(self.select_target_weight) and self.select_target_weight >= 0):
            raise ValueError(
                f"TrainConfig.select_target_weight must be >= 0, got {self.select_target_weight}"
            )
        if self.select_target_weight and not self.model.marker_select:
            raise ValueError(
                "TrainConfig.select_target_weight trains marker_select's gate; it needs it"
            )
        if self.route_by_label and not (self.model.select_mixture and self.select_target_weight):
            raise ValueError(
                "TrainConfig.route_by_label routes select_mixture's experts by the label that "
                "select_target_weight teaches; it needs both"
            )
        if self.select_target_weight and not self.switches.marker_loss:
            raise ValueError(
                f"TrainConfig.select_target_weight learns from the markers; method {self.method} "
                "trains none"
            )
        if self.causal_loss not in CAUSAL_LOSSES:
            raise ValueError(
                f"TrainConfig.causal_loss must be one of {CAUSAL_LOSSES}, got {self.causal_loss!r}"
            )
        if self.phase2_select not in PHASE2_SELECTIONS:
            raise ValueError(
                f"TrainConfig.phase2_select must be one of {PHASE2_SELECTIONS}, got {self.phase2_select!r}"
            )
        if self.phase1_play_frames < 0:
            raise ValueError(
                f"TrainConfig.phase1_play_frames must be >= 0, got {self.phase1_play_frames}"
            )
        if self.demos < 0 or self.play < -1:
            raise ValueError(
                f"TrainConfig.demos must be >= 0 and play >= -1, got {self.demos}, {self.play}"
            )

    @property
    def switches(self) -> MethodSwitches:
        return MethodSwitches.of(self.method)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["model"] = ModelConfig.from_dict(d["model"])
        d.setdefault("precise_norm", False)  # saved before precise BatchNorm existed
        d.setdefault("phase1_play_frames", 0)  # and before phase 1 saw play frames
        return cls(**d)


def preset(name: str, method: str, **overrides: Any) -> TrainConfig:
    """The ``fast`` (2-core CPU, minutes) or ``paper`` (the paper's recipe) configuration.

    The fast preset gives the methods that train markers (civil, explicit) marker_select's
    gate as a mixture, taught the marker each demonstration reached: on light (seeds 0 and
    1) CIVIL went from 0.10 to 0.84-0.86 on test scenes with it; through the runtime it
    reached 0.84 and 0.88 on light against BC's 0.02 and 0.04, and 0.84 and 0.32 on stack
    against BC's 0.02 and 0.00 (seeds 0 and 1; docs/RESULTS.md, twenty-fifth to twenty-ninth
    rounds). Those runs weighed each demonstration's first window 10 for both methods, as
    the reproduction does (``first_window_weight``). The preset's weight is 1: with the gate
    taught, at 1 light's ceiling lost 2 of 30 test scenes and stack's gained 2 (twenty-sixth
    round). Turning the gate off (``marker_select=False``, or asking for ``marker_tokens``)
    turns off what teaches it, unless that is set too. On pick's one marker the gate has
    nothing to choose and the policy is the plain one (``ModelConfig.gated``).
    """
    if name == "fast":
        cfg = TrainConfig(method=method, preset="fast")
        if MethodSwitches.of(method).marker_loss:
            cfg = replace(
                cfg,
                model=replace(cfg.model, marker_select=True, select_mixture=True),
                select_target_weight=1.0,
            )
            if overrides.get("marker_tokens") and "marker_select" not in overrides:
                overrides["marker_select"] = False  # a token per marker is the other structure
            if overrides.get("marker_select") is False:
                overrides.setdefault("select_mixture", False)
                overrides.setdefault("select_target_weight", 0.0)
    elif name == "paper":
        cfg = TrainConfig(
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
            val_fraction=0.1,
            shift_px=0,
            detach_explicit=False,
            phase1_play_frames=0,  # the paper's phase 1 trains on demonstrations only
        )
    else:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    model_overrides = {
        k: overrides.pop(k) for k in list(overrides) if k in ModelConfig.__dataclass_fields__
    }
    if model_overrides:  # with the training's, in one go: each is checked against the other
        overrides["model"] = replace(cfg.model, **model_overrides)
    return replace(cfg, **overrides) if overrides else cfg
