"""The CIVIL networks, top to bottom: image encoders, the policy transformer, the model.

Letters used in shape comments:
    B  batch            T  timesteps in a window (k + 1)
    N  tokens per step (4: state, explicit, static, ego)   D  token size (128)
    C  channels         H, W  image height and width
    d_b  marker dimension (= dim of phi_explicit)

Images enter every encoder as uint8 (B, H, W, 3), the way cameras give them; scaling,
resizing and layout happen inside, so that the exported graph takes camera pixels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from civil.trainer.config import ModelConfig
from civil.trainer.kinematics import FrankaKinematics

RELATIVE_SCALE_M = 0.1  # relative marker positions enter the policy in tenths of a metre

# ---------------------------------------------------------------- image encoders


def preprocess(images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, h, w) in [-1, 1] at ``size`` = (h, w)."""
    x = images.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    return x.contiguous(memory_format=torch.channels_last)


class SpatialSoftmax(nn.Module):
    """Expected image coordinates of each channel's softmax: (B, C, H, W) -> (B, 2C) in [-1, 1].

    Each channel has a learnt temperature, so that a keypoint can sharpen onto one small
    object instead of averaging over the image (a 5 cm block is a few pixels wide).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.log_gain = nn.Parameter(torch.zeros(1, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=torch.float32)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=torch.float32)
        logits = x.float().reshape(b, c, h * w) * self.log_gain.exp()
        p = torch.softmax(logits, dim=-1).reshape(b, c, h, w)
        ex = (p.sum(dim=2) * xs).sum(dim=-1)  # (B, C)
        ey = (p.sum(dim=3) * ys).sum(dim=-1)
        return torch.cat([ex, ey], dim=1)


class SmallCNN(nn.Module):
    """A CPU-sized encoder: strided convolutions, spatial-softmax keypoints, linear heads.

    The head of the implicit features also sees the global average of the last feature
    map, batch-normalised: an appearance feature (is the bulb yellow?) that varies across
    images from initialisation on, where a keypoint's position moves by a fraction of a
    pixel when an object of a few pixels changes colour. The first ``explicit_dim`` outputs
    (the explicit features) come from a head of their own that sees the keypoints only, so
    where an object is does not move with how the whole image looks.
    """

    def __init__(
        self,
        channels: tuple[int, ...],
        strides: tuple[int, ...],
        keypoints: int,
        out_dim: int,
        explicit_dim: int = 0,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for i, (c, stride) in enumerate(zip(channels, strides, strict=True)):
            layers += [
                nn.Conv2d(c_in, c, 5 if i == 0 else 3, stride, padding=2 if i == 0 else 1),
                nn.GroupNorm(8, c),
                nn.ReLU(inplace=True),
            ]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.keypoints = nn.Conv2d(c_in, keypoints, 1)
        self.softmax = SpatialSoftmax(keypoints)
        self.pool_norm = nn.BatchNorm1d(c_in)
        if not 0 <= explicit_dim < out_dim:
            raise ValueError(f"explicit_dim must be in [0, {out_dim}), got {explicit_dim}")
        self.explicit_head = _mlp(2 * keypoints, explicit_dim) if explicit_dim else None
        self.head = _mlp(2 * keypoints + c_in, out_dim - explicit_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.body(x)
        points = self.softmax(self.keypoints(f)).float()
        pooled = self.pool_norm(f.float().mean(dim=(2, 3)))
        rest = self.head(torch.cat([points, pooled], dim=1))
        if self.explicit_head is None:
            return rest
        return torch.cat([self.explicit_head(points), rest], dim=1)


def _mlp(d_in: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, 256), nn.ReLU(inplace=True), nn.Linear(256, d_out))


class BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class ResNet18(nn.Module):
    """ResNet-18 with torchvision's parameter names, so a torchvision state_dict loads
    into it; ``fc`` maps the pooled 512 features to ``out_dim``."""

    def __init__(self, out_dim: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        widths = (64, 128, 256, 512)
        c_in = 64
        for i, c in enumerate(widths):
            stride = 1 if i == 0 else 2
            setattr(
                self,
                f"layer{i + 1}",
                nn.Sequential(BasicBlock(c_in, c, stride), BasicBlock(c, c, 1)),
            )
            c_in = c
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, out_dim)
        # torchvision's ImageNet normalisation, expressed for our [-1, 1] input.
        self.register_buffer(
            "mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1) * 2 - 1, persistent=False
        )
        self.register_buffer(
            "std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1) * 2, persistent=False
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1).float())

    def load_torchvision(self, state: dict[str, torch.Tensor]) -> list[str]:
        """Load a torchvision ResNet-18 state_dict except its ImageNet ``fc``; returns the
        names of tensors that were missing from ``state``."""
        own = self.state_dict()
        keep = {
            k: v
            for k, v in state.items()
            if k in own and not k.startswith("fc.") and v.shape == own[k].shape
        }
        missing = sorted(
            k
            for k in own
            if k not in keep and not k.startswith("fc.") and not k.endswith("num_batches_tracked")
        )
        own.update(keep)
        self.load_state_dict(own)
        return missing


class ImageEncoder(nn.Module):
    """uint8 camera image (B, H, W, 3) -> features (B, out_dim)."""

    def __init__(
        self, cfg: ModelConfig, size: tuple[int, int], out_dim: int, explicit_dim: int = 0
    ) -> None:
        super().__init__()
        self.size = tuple(size)
        if cfg.encoder == "resnet18":
            self.net: nn.Module = ResNet18(out_dim)
        else:
            self.net = SmallCNN(
                cfg.cnn_channels,
                cfg.cnn_strides,
                cfg.keypoints,
                out_dim,
                explicit_dim,
            )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(preprocess(images, self.size)).float()


# ---------------------------------------------------------------- policy transformer


def sinusoidal(t: int, d: int) -> torch.Tensor:
    """(T, D) sinusoidal encoding of timesteps 0..T-1."""
    pos = torch.arange(t, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(t, d)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)
    return pe


class Block(nn.Module):
    """Pre-norm transformer encoder layer with an additive attention mask."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape  # (B, T*N, D)
        q, k, v = self.qkv(self.ln1(x)).split(d, dim=2)
        q, k, v = (z.reshape(b, n, self.heads, d // self.heads).transpose(1, 2) for z in (q, k, v))
        att = (q @ k.transpose(-2, -1)) * (
            1.0 / math.sqrt(d // self.heads)
        ) + mask  # (B, h, TN, TN)
        y = torch.softmax(att, dim=-1) @ v
        y = y.transpose(1, 2).reshape(b, n, d)
        x = x + self.drop(self.proj(y))
        return x + self.drop(self.mlp(self.ln2(x)))


class Policy(nn.Module):
    """pi_theta and g_sigma: a window of states and features -> the output for its last step.

    Inputs are normalised; so is the output: the grasp point's twist (6) and the gripper.
    Each step has a state token, an explicit token, a static implicit and an ego token.
    With marker_select's gate (``cfg.gated``) the explicit token holds one marker's row,
    the one of the gate's largest weight (the mean of the rows on a tie, as at the start).
    """

    TOKENS = 4  # per step
    OUT = 7  # twist and gripper

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.token_dim
        self.window = cfg.window
        self.markers = cfg.markers
        self.select_gain = cfg.select_gain
        self.select = None
        if cfg.gated:  # starts at the mean of the markers
            self.select = nn.Linear(cfg.static_implicit_dim + cfg.ego_dim, cfg.markers)
            nn.init.zeros_(self.select.weight)
            nn.init.zeros_(self.select.bias)
        self.embed_state = nn.Linear(cfg.state_token_dim, d)
        self.embed_explicit = nn.Linear(cfg.explicit_token_dim, d)
        self.embed_static = nn.Linear(cfg.static_implicit_dim, d)
        self.embed_ego = nn.Linear(cfg.ego_dim, d)
        self.token_type = nn.Parameter(torch.zeros(self.TOKENS, d))
        self.register_buffer("time_code", sinusoidal(cfg.window, d), persistent=False)
        steps = torch.arange(cfg.window).repeat_interleave(self.TOKENS)  # timestep of each token
        blocked = steps[None, :] > steps[:, None]  # a token sees its own step and earlier ones
        self.register_buffer(
            "mask",
            torch.zeros(len(steps), len(steps)).masked_fill(blocked, float("-inf")),
            persistent=False,
        )
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.dropout) for _ in range(cfg.layers))
        self.ln = nn.LayerNorm(d)
        h = cfg.action_hidden
        self.action = nn.Sequential(
            nn.Linear(d, h), nn.GELU(), nn.Linear(h, h), nn.GELU(), nn.Linear(h, self.OUT)
        )

    @property
    def mixture(self) -> bool:
        """Whether the policy has the gate, which trains as a mixture of experts."""
        return self.select is not None

    def selection(self, static: torch.Tensor, ego: torch.Tensor) -> torch.Tensor:
        """The gate's weights over the markers (..., m) from the implicit features."""
        assert self.select is not None
        logits = self.select_gain * self.select(torch.cat([static, ego], dim=-1))
        return torch.softmax(logits, dim=-1)

    def marker_rows(self, explicit: torch.Tensor) -> torch.Tensor:
        """(B, T, 6m + 3m) -> (B, T, m, 9): each marker's 6 numbers, then its relative position."""
        b, t, _ = explicit.shape
        m = self.markers
        rows = explicit[..., : 6 * m].reshape(b, t, m, 6)
        return torch.cat([rows, explicit[..., 6 * m :].reshape(b, t, m, 3)], dim=-1)

    def forward(
        self, state: torch.Tensor, explicit: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        if self.select is None:
            return self.act(state, explicit, static, ego)
        weights = self.selection(static, ego)  # (B, T, m)
        top = (weights == weights.amax(dim=-1, keepdim=True)).to(weights.dtype)
        weights = top / top.sum(dim=-1, keepdim=True)
        chosen = (weights[..., None] * self.marker_rows(explicit)).sum(dim=2)
        return self.act(state, chosen, static, ego)

    def each_marker(
        self, state: torch.Tensor, explicit: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The gate's experts: the output with each marker's row alone in the explicit
        token (B, m, out), and the gate's weights at the window's last step (B, m)."""
        rows = self.marker_rows(explicit)  # (B, T, m, 9)
        b, t, m, _ = rows.shape
        # All experts in one pass: the batch repeated once per marker, (m*B, T, *).
        outs = self.act(
            state.repeat(m, 1, 1),
            rows.permute(2, 0, 1, 3).reshape(m * b, t, -1),
            static.repeat(m, 1, 1),
            ego.repeat(m, 1, 1),
        )
        return outs.reshape(m, b, -1).transpose(0, 1), self.selection(static[:, -1], ego[:, -1])

    def act(
        self, state: torch.Tensor, marked: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        """The transformer and the action network on the explicit token's input ``marked``."""
        b, t, _ = state.shape  # (B, T, *)
        tokens = torch.stack(
            [
                self.embed_state(state),
                self.embed_explicit(marked),
                self.embed_static(static),
                self.embed_ego(ego),
            ],
            dim=2,
        )  # (B, T, N, D)
        tokens = tokens + self.token_type + self.time_code[:t, None, :]
        n = self.TOKENS
        x = tokens.reshape(b, t * n, -1)  # (B, T*N, D)
        mask = self.mask[: t * n, : t * n]
        for block in self.blocks:
            x = block(x, mask)
        last = self.ln(x[:, -n:, :]).mean(dim=1)  # the action token of step t: (B, D)
        return self.action(last)


# ---------------------------------------------------------------- the model


class Encoders(nn.Module):
    """One encoder per camera. The static one's output is [phi_explicit, phi_implicit]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.marker_dim = cfg.marker_dim
        self.static = ImageEncoder(
            cfg, cfg.static_size, cfg.marker_dim + cfg.static_implicit_dim, cfg.marker_dim
        )
        self.ego = ImageEncoder(cfg, cfg.ego_size, cfg.ego_dim)

    def forward(
        self, static: torch.Tensor, ego: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """uint8 images -> (phi_explicit (B, d_b), phi_implicit (B, ds), phi_ego (B, de))."""
        s = self.static(static)
        return s[:, : self.marker_dim], s[:, self.marker_dim :], self.ego(ego)


class CivilModel(nn.Module):
    """f_psi (``encoders``), c_lambda (``causal``), and the policy, with the normalisation
    statistics of states, actions, twists, markers and grasp points as buffers.

    The marker network h is the identity (as in the paper): phi_explicit is compared with
    the normalised marker readings directly. The state token gets the grasp point computed
    from the joint positions by the Franka's forward kinematics, the explicit token each
    marker's position relative to it; the policy predicts the grasp point's twist, and
    resolved-rate control inside the model turns it into joint velocities.
    """

    def __init__(self, cfg: ModelConfig, with_causal: bool) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoders = Encoders(cfg)
        self.causal = Encoders(cfg) if with_causal else None
        self.policy = Policy(cfg)
        self.kinematics = FrankaKinematics()
        for name, dim in (
            ("state", cfg.state_dim),
            ("action", cfg.action_dim),
            ("marker", cfg.marker_dim),
            ("grasp", 3),
            ("twist", 6),
        ):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))
        # The static camera's pose in the robot's frame (for the relative markers).
        self.register_buffer("base_from_static", torch.eye(4))

    def run_encoders(self) -> Encoders:
        """The encoders the robot runs: the causal ones where the method trains them."""
        return self.causal if self.causal is not None else self.encoders

    def normalise_state(self, x: torch.Tensor, grasp: torch.Tensor | None = None) -> torch.Tensor:
        """Raw states (..., 8) -> the state token's normalised input: the joint positions,
        the gripper width and the grasp point (``grasp`` (..., 3) where the caller has it)."""
        if grasp is None:
            grasp = self.kinematics(x[..., :7])
        out = (x - self.state_mean) / self.state_std
        return torch.cat([out, (grasp - self.grasp_mean) / self.grasp_std], dim=-1)

    def explicit_input(
        self, explicit: torch.Tensor, state: torch.Tensor, grasp: torch.Tensor | None = None
    ) -> torch.Tensor:
        """phi_explicit (..., d_b) and raw states (..., 8) -> the explicit token's input:
        phi_explicit, then each marker's position minus the grasp point (robot frame, in
        units of RELATIVE_SCALE_M)."""
        if grasp is None:
            grasp = self.kinematics(state[..., :7])
        with torch.autocast(explicit.device.type, enabled=False):
            b = explicit.float() * self.marker_std + self.marker_mean
            rel = (self.marker_positions(b) - grasp[..., None, :]) / RELATIVE_SCALE_M
            return torch.cat([explicit.float(), rel.flatten(-2)], dim=-1)

    def marker_positions(self, readings: torch.Tensor) -> torch.Tensor:
        """Raw marker readings (..., 6m) -> each marked object's position in the robot's
        frame (..., m, 3), through the static camera's pose."""
        rot, shift = self.base_from_static[:3, :3], self.base_from_static[:3, 3]
        at = readings.reshape(*readings.shape[:-1], self.cfg.markers, 6)[..., :3]
        return at @ rot.T + shift

    def policy_inputs(
        self, state: torch.Tensor, explicit: torch.Tensor, grasp: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw states (..., 8) and phi_explicit -> the state and explicit tokens' inputs."""
        if grasp is None:
            grasp = self.kinematics(state[..., :7])  # once, for both tokens
        return self.normalise_state(state, grasp), self.explicit_input(explicit, state, grasp)

    def policy_forward(
        self, state: torch.Tensor, explicit: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        """Raw state window (B, T, 8) and features -> the policy's normalised output."""
        return self.policy(*self.policy_inputs(state, explicit), static, ego)

    def policy_error(
        self,
        state: torch.Tensor,
        explicit: torch.Tensor,
        static: torch.Tensor,
        ego: torch.Tensor,
        target: torch.Tensor,
        grasp: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Each window's squared error against ``policy_target``'s (B, *), averaged over
        the outputs (B,): L_policy's terms. In training with the gate, the gate's weighted
        sum of each marker's own error; otherwise that of the policy's output.
        ``grasp`` (B, T, 3): the state window's grasp points, where the caller has them."""
        state_in, explicit_in = self.policy_inputs(state, explicit, grasp)
        if not (self.training and self.policy.mixture):
            pred = self.policy(state_in, explicit_in, static, ego)
            return ((pred.float() - target) ** 2).mean(dim=-1)
        outs, weights = self.policy.each_marker(state_in, explicit_in, static, ego)
        errors = ((outs.float() - target[:, None]) ** 2).mean(dim=-1)  # (B, m)
        return (weights.float() * errors).sum(dim=-1)

    def policy_target(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Raw states and actions (B, 8) -> what ``policy_forward`` is trained to give."""
        twist = self.kinematics.twist(state[..., :7], action[..., :7])
        return torch.cat(
            [
                (twist - self.twist_mean) / self.twist_std,
                (action[..., 7:] - self.action_mean[7:]) / self.action_std[7:],
            ],
            dim=-1,
        )

    def act(
        self, state: torch.Tensor, explicit: torch.Tensor, static: torch.Tensor, ego: torch.Tensor
    ) -> torch.Tensor:
        """Raw state window (B, T, 8) and features -> raw action (B, 8): what gets exported."""
        out = self.policy_forward(state, explicit, static, ego)
        twist = out[:, :6] * self.twist_std + self.twist_mean
        q = state[:, -1, :7]
        dq = self.kinematics.joint_velocities(q, twist, self.state_mean[:7].expand_as(q))
        gripper = out[:, 6:] * self.action_std[7:] + self.action_mean[7:]
        return torch.cat([dq, gripper], dim=-1)
