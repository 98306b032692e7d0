"""The Franka Panda's published kinematic parameters, shared by the trainer's torch
kinematics (inside the model and its ONNX graph) and the recorder's numpy kinematics
(teleoperation): Franka's Denavit-Hartenberg table in Craig's convention, base frame at
the robot's base, and the grasp point between the fingertips (pybullet_data's
``panda_grasptarget``; Franka's nominal TCP is 0.1034 m beyond the flange)."""

from __future__ import annotations

import math

# (a m, d m, alpha rad) per joint; theta is the joint position.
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
GRASP_OFFSET = 0.105  # m, flange to the grasp point along the flange's z axis
# The Franka Hand sits on the flange turned -45 degrees about its z axis (panda.urdf's
# panda_hand_joint); the hand frame is ``panda_hand``, where a hand camera's mount is given.
HAND_YAW_ON_FLANGE = -math.pi / 4
