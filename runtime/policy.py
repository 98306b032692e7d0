"""The exported policy in onnxruntime: causal encoders once per new frame, a ring buffer of
k+1 steps of states and features, the policy once per tick."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from civil.runtime.cameras import fit
from civil.runtime.model_dir import ModelMeta, verify


class ModelOutputError(RuntimeError):
    """A model produced NaN or infinity."""


@dataclass(frozen=True)
class StaticFeatures:
    explicit: np.ndarray  # (d_b,) normalised, the policy's input
    implicit: np.ndarray  # (ds,)
    markers: np.ndarray  # (d_b,) phi_explicit in marker units: per object [x y z rx ry rz], m / rad


def _finite(name: str, *arrays: np.ndarray) -> None:
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ModelOutputError(f"{name} returned NaN or inf")


class PolicyRunner:
    """Checks a model directory, then runs it. ``threads`` is onnxruntime's intra-op
    thread count per session (1 leaves the other core to the controller and cameras on a
    2-core computer)."""

    def __init__(self, model_dir: Path, threads: int = 1) -> None:
        self.meta: ModelMeta
        self.meta, self._sessions = verify(model_dir, threads)
        self._static_cam = self.meta.camera("static")
        self._ego_cam = self.meta.camera("ego")
        self._window: deque[tuple[np.ndarray, ...]] = deque(maxlen=self.meta.window)

    def encode_static(self, rgb: np.ndarray) -> StaticFeatures:
        img = fit(rgb, self._static_cam.width, self._static_cam.height)[None]
        explicit, implicit, markers = self._sessions["static_encoder"].run(None, {"image": img})
        _finite("static encoder", explicit, implicit, markers)
        return StaticFeatures(explicit[0], implicit[0], markers[0])

    def encode_ego(self, rgb: np.ndarray) -> np.ndarray:
        img = fit(rgb, self._ego_cam.width, self._ego_cam.height)[None]
        (ego,) = self._sessions["ego_encoder"].run(None, {"image": img})
        _finite("ego encoder", ego)
        return ego[0]

    def reset(self) -> None:
        self._window.clear()

    def push(self, state: np.ndarray, static: StaticFeatures, ego: np.ndarray) -> None:
        """Add one timestep; the first one fills the whole window (as in training, where
        the first frame repeats at an episode's start)."""
        step = (np.asarray(state, np.float32), static.explicit, static.implicit, ego)
        if not self._window:
            self._window.extend([step] * self.meta.window)
        else:
            self._window.append(step)

    def act(self) -> np.ndarray:
        """(8,) action: 7 joint velocities (rad/s) and the gripper command."""
        if len(self._window) < self.meta.window:
            raise RuntimeError("push() at least one step before act()")
        cols = [np.stack(c)[None] for c in zip(*self._window, strict=True)]
        feeds = dict(zip(("state", "explicit", "static", "ego"), cols, strict=True))
        (action,) = self._sessions["policy"].run(None, feeds)
        _finite("policy", action)
        return action[0].astype(np.float64)
