"""The on-robot runtime: capture, ONNX inference, Ruckig smoothing, Zenoh, Rerun, safety.

This package must never import torch or pybullet (a test checks it).
"""

__version__ = "0.1.0"
