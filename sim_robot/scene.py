"""Scenes as data: the table's objects, their shapes, poses and colours.

A scene is a JSON document; the driver loads one on every reset request. The task layer
(scenarios, success detectors) builds on this module.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any

SHAPES = ("box", "sphere", "cylinder")
SCENE_FORMAT = 1


class SceneError(ValueError):
    """A scene document that cannot be loaded; the message names the field."""


def _floats(value: Any, n: int, what: str) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise SceneError(f"{what} must be a list of {n} numbers, got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise SceneError(f"{what} must be a list of {n} numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise SceneError(f"{what} must be finite, got {value!r}")
    return out


@dataclass(frozen=True)
class ObjectSpec:
    """One rigid object. Sizes in m; for a box ``size`` holds the three full edge lengths,
    for a sphere (diameter, -, -), for a cylinder (diameter, -, height)."""

    name: str
    shape: str = "box"
    size: tuple[float, float, float] = (0.05, 0.05, 0.05)
    position: tuple[float, float, float] = (0.5, 0.0, 0.025)  # m, world frame
    yaw: float = 0.0  # rad about world z
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    mass: float = 0.1  # kg; 0 makes the object static
    category: str = ""  # words for language grounding ("block", "light bulb"); default: shape

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise SceneError(f"object name must be a non-empty string, got {self.name!r}")
        if self.shape not in SHAPES:
            raise SceneError(
                f"object {self.name!r}: shape must be one of {SHAPES}, got {self.shape!r}"
            )
        object.__setattr__(self, "size", _floats(self.size, 3, f"object {self.name!r} size"))
        object.__setattr__(
            self, "position", _floats(self.position, 3, f"object {self.name!r} position")
        )
        object.__setattr__(self, "rgba", _floats(self.rgba, 4, f"object {self.name!r} rgba"))
        if any(s <= 0 for s in self.size):
            raise SceneError(f"object {self.name!r}: size must be positive, got {self.size}")
        if not all(0.0 <= c <= 1.0 for c in self.rgba):
            raise SceneError(f"object {self.name!r}: rgba must lie in [0, 1], got {self.rgba}")
        if not (isinstance(self.mass, int | float) and math.isfinite(self.mass) and self.mass >= 0):
            raise SceneError(f"object {self.name!r}: mass must be >= 0, got {self.mass!r}")
        if not (isinstance(self.yaw, int | float) and math.isfinite(self.yaw)):
            raise SceneError(f"object {self.name!r}: yaw must be a finite number, got {self.yaw!r}")


@dataclass(frozen=True)
class Scene:
    """What stands on the table."""

    objects: tuple[ObjectSpec, ...] = field(default_factory=tuple)
    name: str = "scene"

    def __post_init__(self) -> None:
        names = [o.name for o in self.objects]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SceneError(f"scene {self.name!r}: duplicate object names {dupes}")

    def to_json(self) -> str:
        doc = {
            "format": SCENE_FORMAT,
            "name": self.name,
            "objects": [asdict(o) for o in self.objects],
        }
        return json.dumps(doc)

    @classmethod
    def from_dict(cls, doc: Any) -> Scene:
        if not isinstance(doc, dict):
            raise SceneError(f"a scene must be a JSON object, got {type(doc).__name__}")
        if doc.get("format", SCENE_FORMAT) != SCENE_FORMAT:
            raise SceneError(
                f"scene format {doc.get('format')!r}, this version reads {SCENE_FORMAT}"
            )
        objects = doc.get("objects", [])
        if not isinstance(objects, list):
            raise SceneError("scene 'objects' must be a list")
        specs = []
        known = set(ObjectSpec.__dataclass_fields__)
        for i, o in enumerate(objects):
            if not isinstance(o, dict):
                raise SceneError(f"scene object {i} must be a JSON object")
            unknown = set(o) - known
            if unknown:
                raise SceneError(f"scene object {i}: unknown fields {sorted(unknown)}")
            if "name" not in o:
                raise SceneError(f"scene object {i}: missing 'name'")
            specs.append(ObjectSpec(**o))
        return cls(objects=tuple(specs), name=str(doc.get("name", "scene")))

    @classmethod
    def from_json(cls, text: str) -> Scene:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SceneError(f"scene is not valid JSON: {exc}") from None
        return cls.from_dict(doc)


def default_scene() -> Scene:
    """A few blocks on the table: what ``civil-sim`` loads when asked for no scene."""
    return Scene(
        name="default",
        objects=(
            ObjectSpec(
                "red block",
                position=(0.55, 0.10, 0.025),
                rgba=(0.85, 0.1, 0.1, 1),
                category="block",
            ),
            ObjectSpec(
                "blue block",
                position=(0.50, -0.15, 0.025),
                rgba=(0.1, 0.2, 0.85, 1),
                category="block",
            ),
            ObjectSpec(
                "green block",
                position=(0.65, -0.05, 0.025),
                yaw=0.6,
                rgba=(0.1, 0.7, 0.2, 1),
                category="block",
            ),
            ObjectSpec(
                "yellow ball",
                shape="sphere",
                size=(0.05, 0.05, 0.05),
                position=(0.45, 0.25, 0.025),
                rgba=(0.9, 0.85, 0.1, 1),
                category="ball",
            ),
        ),
    )
