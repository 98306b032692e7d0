"""The Franka Panda's kinematics in torch: the grasp point, its Jacobian, resolved rates.

The policy's state token sees where the hand is, not only the joint angles: from 40
demonstrations a network does not learn the arm's kinematics to the centimetre a grasp
needs, and the relation between the hand and the block is what the expert acts on.
Computed inside the model (and so inside the exported ONNX graph) from the joint
positions the robot reports; nothing changes on the wire.

Franka's published parameters (``civil.common.panda``): the Denavit-Hartenberg table in
Craig's convention and the grasp point 0.105 m beyond the flange.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import nn

from civil.common.panda import DH, FLANGE_D, GRASP_OFFSET

DAMPING = 0.02  # damped least squares: bounds joint speed near singularities
POSTURE_GAIN = 1.0  # 1/s, the null-space pull toward the demonstrations' posture


class FrankaKinematics(nn.Module):
    """Forward kinematics, the grasp point's Jacobian, and resolved-rate control.

    ``forward`` maps (..., 7) joint positions (rad) to the (..., 3) grasp point (m) in the
    robot's base frame. Everything is batched torch arithmetic, so it exports to ONNX, and
    runs in float32 under bfloat16 autocast too (bfloat16 put the grasp point up to 6 mm
    off, and the robot runs the float32 graph).
    """

    def __init__(self) -> None:
        super().__init__()
        dh = torch.tensor(DH, dtype=torch.float32)
        self.register_buffer("a", dh[:, 0], persistent=False)
        self.register_buffer("d", dh[:, 1], persistent=False)
        self.register_buffer("cos_alpha", torch.cos(dh[:, 2]), persistent=False)
        self.register_buffer("sin_alpha", torch.sin(dh[:, 2]), persistent=False)
        self.register_buffer(
            "tip", torch.tensor([0.0, 0.0, FLANGE_D + GRASP_OFFSET, 1.0]), persistent=False
        )

    def joint_frames(self, q: torch.Tensor) -> torch.Tensor:
        """(N, 7) joint positions -> (N, 7, 4, 4): base-from-frame i; joint i turns about
        frame i's z axis through its origin (Craig's convention)."""
        with torch.autocast(q.device.type, enabled=False):
            return self._joint_frames(q.float())

    def _joint_frames(self, q: torch.Tensor) -> torch.Tensor:
        ct, st = torch.cos(q), torch.sin(q)  # (N, 7)
        zero, one = torch.zeros_like(ct), torch.ones_like(ct)
        # Craig: Rx(alpha) Tx(a) Rz(theta) Tz(d), each (N, 7, 4, 4)
        a, d = self.a.expand_as(ct), self.d.expand_as(ct)
        ca, sa = self.cos_alpha.expand_as(ct), self.sin_alpha.expand_as(ct)
        rows = (
            (ct, -st, zero, a),
            (st * ca, ct * ca, -sa, -d * sa),
            (st * sa, ct * sa, ca, d * ca),
            (zero, zero, zero, one),
        )
        t = torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)
        poses = [t[:, 0]]
        for i in range(1, 7):
            poses.append(poses[-1] @ t[:, i])
        return torch.stack(poses, dim=1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        shape = q.shape[:-1]
        frames = self.joint_frames(q.reshape(-1, 7))
        with torch.autocast(q.device.type, enabled=False):
            return (frames[:, 6] @ self.tip)[:, :3].reshape(*shape, 3)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """(N, 7) joint positions -> (N, 6, 7): the grasp point's linear velocity (m/s,
        rows 0-2) and the hand's angular velocity (rad/s, rows 3-5), base frame, per
        joint velocity."""
        frames = self.joint_frames(q)
        with torch.autocast(q.device.type, enabled=False):
            tip = (frames[:, 6] @ self.tip)[:, :3]  # (N, 3)
            axes = frames[:, :, :3, 2]  # (N, 7, 3)
            origins = frames[:, :, :3, 3]
            linear = torch.cross(axes, tip[:, None, :] - origins, dim=-1)
            return torch.cat([linear, axes], dim=-1).transpose(1, 2)

    def twist(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor:
        """(..., 7) positions and velocities -> (..., 6) grasp-point twist (J dq)."""
        shape = q.shape[:-1]
        j = self.jacobian(q.reshape(-1, 7))
        with torch.autocast(q.device.type, enabled=False):
            return (j @ dq.reshape(-1, 7, 1).float()).reshape(*shape, 6)

    def joint_velocities(
        self,
        q: torch.Tensor,
        twist: torch.Tensor,
        posture: torch.Tensor,
        gain: float = POSTURE_GAIN,
        damping: float = DAMPING,
    ) -> torch.Tensor:
        """Resolved-rate control: (N, 7) positions and (N, 6) wanted twists -> (N, 7) joint
        velocities. Damped least squares, dq = n + J^T (J J^T + damping^2 I)^-1 (v - J n),
        where n = gain (posture - q) pulls the arm toward ``posture`` in the null space of
        the task (the redundant seventh joint)."""
        j = self.jacobian(q)
        with torch.autocast(q.device.type, enabled=False):
            n = gain * (posture.float() - q.float())
            a = j @ j.transpose(1, 2) + damping**2 * torch.eye(6, dtype=j.dtype)
            rhs = twist.float() - (j @ n[..., None])[..., 0]
            return n + (j.transpose(1, 2) @ spd_solve(a, rhs)[..., None])[..., 0]


def spd_solve(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, n, n) symmetric positive definite, (N, n) -> x with a x = b, by Cholesky.

    Unrolled for the small fixed n, so that the ONNX graph needs no linear-algebra op.
    """
    n = a.shape[-1]
    zero = torch.zeros_like(b[:, 0])

    def dot(terms: Iterator[torch.Tensor]) -> torch.Tensor:
        return sum(terms, zero)

    low: dict[tuple[int, int], torch.Tensor] = {}  # the Cholesky factor L, a = L L^T
    for i in range(n):
        for k in range(i + 1):
            s = a[:, i, k] - dot(low[i, m] * low[k, m] for m in range(k))
            low[i, k] = torch.sqrt(s) if i == k else s / low[k, k]
    y: list[torch.Tensor] = []  # L y = b
    for i in range(n):
        y.append((b[:, i] - dot(low[i, m] * y[m] for m in range(i))) / low[i, i])
    x = [zero] * n  # L^T x = y
    for i in reversed(range(n)):
        x[i] = (y[i] - dot(low[m, i] * x[m] for m in range(i + 1, n))) / low[i, i]
    return torch.stack(x, dim=-1)
