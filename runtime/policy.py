"""The exported policy in onnxruntime: the causal encoders (once per new frame, on the
loop's encoder threads), a ring buffer of k+1 steps of states and features, the policy
once per tick."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from civil.runtime.cameras import fit
from civil.runtime.model_dir import ModelMeta, SessionSettings, verify

log = logging.getLogger(__name__)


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
    2-core computer); ``settings`` gives every session setting instead.

    :meth:`encode_static` and :meth:`encode_ego` may run at once on two threads (the
    loop's encoder threads: onnxruntime releases the GIL while it computes), so that with
    one intra-op thread each the two cameras' encoders use the two cores."""

    def __init__(
        self, model_dir: Path, threads: int = 1, settings: SessionSettings | None = None
    ) -> None:
        self.settings = settings or SessionSettings(intra_op_threads=threads)
        self.meta: ModelMeta
        self.meta, self._sessions = verify(model_dir, self.settings)
        self._static_cam = self.meta.camera("static")
        self._ego_cam = self.meta.camera("ego")
        self._window: deque[tuple[np.ndarray, ...]] = deque(maxlen=self.meta.window)
        log.info("model %s: %s", model_dir, self.meta.describe())

    @property
    def precision(self) -> str:
        """The encoders' precision, as the export recorded it ("float32", "int8-static")."""
        return self.meta.precision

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
