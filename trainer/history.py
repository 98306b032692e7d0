"""A training's history: one row per epoch of either phase, as the checkpoint keeps it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class History:
    epoch: list[int] = field(default_factory=list)
    phase: list[int] = field(default_factory=list)
    train_policy: list[float] = field(default_factory=list)
    train_explicit: list[float] = field(default_factory=list)
    train_causal: list[float] = field(default_factory=list)
    train_policy_first: list[float] = field(default_factory=list)  # demos' first windows
    val_action_mse: list[float] = field(default_factory=list)
    val_policy_first: list[float] = field(default_factory=list)  # validation demos' first windows
    val_policy: list[float] = field(default_factory=list)  # weighted as L_policy
    # Phase 2: L_causal + L_explicit on the validation episodes' frames (NaN in phase 1).
    val_causal: list[float] = field(default_factory=list)
    # What the phase chose its epoch by (NaN: an epoch that could not be kept, such as an
    # end-to-end epoch of phase 1 before the policy's epochs on cached features).
    val_select: list[float] = field(default_factory=list)
    # The gate: its choice's share of the validation windows whose demonstration reached a
    # marker (NaN without the gate or markers).
    val_gate_accuracy: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> History:
        """A recorded history; a column it lacks (one newer than the record) reads NaN."""
        rows = len(d.get("epoch", []))
        return cls(**{k: list(d.get(k, [float("nan")] * rows)) for k in cls.__dataclass_fields__})

    def add(self, **row: float) -> None:
        for k, v in row.items():
            getattr(self, k).append(v)

    def as_dict(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in self.__dict__.items()}

    def kept(self) -> int:
        """The row of the epoch the training kept: the last phase's lowest ``val_select``."""
        last = self.phase[-1]
        rows = [
            i for i, p in enumerate(self.phase) if p == last and math.isfinite(self.val_select[i])
        ]
        return min(rows, key=lambda i: self.val_select[i], default=len(self.phase) - 1)
