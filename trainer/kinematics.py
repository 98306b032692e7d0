"""The Franka Panda's forward kinematics in torch: joint positions -> grasp point.

The policy's state token sees where the hand is, not only the joint angles: from 40
demonstrations a network does not learn the arm's kinematics to the centimetre a grasp
needs, and the relation between the hand and the block is what the expert acts on.
Computed inside the model (and so inside the exported ONNX graph) from the joint
positions the robot reports; nothing changes on the wire.

Franka's published Denavit-Hartenberg parameters (Craig's convention), base frame at
the robot's base; the grasp point is 0.105 m beyond the flange along its z axis (between
the fingertips, as pybullet_data's panda_grasptarget; Franka's nominal TCP is 0.1034 m).
"""

from __future__ import annotations

import math

import torch
from torch import nn

# (a, d, alpha) per joint; theta is the joint position.
DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D = 0.107  # m, joint 7 to the flange
GRASP_OFFSET = 0.105  # m, flange to the grasp point


class GraspPoint(nn.Module):
    """(..., 7) joint positions (rad) -> (..., 3) grasp point (m) in the robot's base frame."""

    def __init__(self) -> None:
        super().__init__()
        dh = torch.tensor(DH, dtype=torch.float32)
        self.register_buffer("a", dh[:, 0], persistent=False)
        self.register_buffer("d", dh[:, 1], persistent=False)
        self.register_buffer("cos_alpha", torch.cos(dh[:, 2]), persistent=False)
        self.register_buffer("sin_alpha", torch.sin(dh[:, 2]), persistent=False)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        shape = q.shape[:-1]
        q = q.reshape(-1, 7).float()
        ct, st = torch.cos(q), torch.sin(q)  # (N, 7)
        ca, sa = self.cos_alpha, self.sin_alpha
        zero, one = torch.zeros_like(ct), torch.ones_like(ct)
        # Craig: Rx(alpha) Tx(a) Rz(theta) Tz(d), each (N, 7, 4, 4)
        a, d = self.a.expand_as(ct), self.d.expand_as(ct)
        ca, sa = ca.expand_as(ct), sa.expand_as(ct)
        rows = (
            (ct, -st, zero, a),
            (st * ca, ct * ca, -sa, -d * sa),
            (st * sa, ct * sa, ca, d * ca),
            (zero, zero, zero, one),
        )
        t = torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)
        pose = t[:, 0]
        for i in range(1, 7):
            pose = pose @ t[:, i]
        point = torch.tensor([0.0, 0.0, FLANGE_D + GRASP_OFFSET, 1.0], device=q.device)
        return (pose @ point)[:, :3].reshape(*shape, 3)
