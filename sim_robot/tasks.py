"""The three tasks, their train and test scenario distributions, and success detectors.

Each task has a train distribution in which a distractor is correlated with what matters
(the paper's causal-confusion setting) and the target sits only in some regions, and a
test distribution in which the correlation is broken and the target can be anywhere.
Every scenario records whether its target lies in a region seen in training.

- ``pick``: lift the red block. Train: the block on the left or right of the table, a
  green block at a fixed offset from it. Test: anywhere, the green block anywhere. A red
  ball, anywhere in both splits, shares the target's colour, so that the green block (the
  only green thing) is the easier cue to where the hand goes in training: colour alone does
  not find the red block, its shape does.
- ``light``: press the green button if the light is on, the blue one if it is off. Train:
  a toy block's colour tracks the light, one button on each side of the table (which side
  is drawn per scenario, so a side never names a button). Test: the toy block's colour is
  random, the buttons anywhere.
- ``stack``: the red block starts in the gripper; put it on the blue block if the light is
  on, on the pink one if off. Train: the toy block's colour tracks the light, blocks in
  the middle rows. Test: random colour, blocks anywhere.

A scenario is data (:class:`Scenario`, JSON); a scenario set is a JSON file
``{"format": 1, "scenarios": [...]}``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from civil.runtime.limits import N_JOINTS
from civil.sim_robot.scene import ObjectSpec, Scene, SceneError
from civil.sim_robot.world import FINGER_JOINTS, GRASP_LINK, HOME_Q, World

TASKS = ("pick", "light", "stack")
SPLITS = ("train", "test")
SCENARIO_FORMAT = 1

BLOCK = 0.05  # m, edge of every block
MIN_GAP = 0.10  # m between object centres on the table
BULB = "light bulb"
LIGHT_ON_RGBA = (1.0, 0.85, 0.1, 1.0)
LIGHT_OFF_RGBA = (0.55, 0.55, 0.6, 1.0)
TOY_ON_RGBA = (
    1.0,
    0.45,
    0.0,
    1.0,
)  # orange: what the toy block shows with the light on in training
TOY_OFF_RGBA = (0.45, 0.1, 0.65, 1.0)  # purple
LIFT_HEIGHT = 0.10  # m the red block's bottom must clear the table for a pick
BUTTON_HEIGHT = 0.02
LAMP_XY = (0.27, 0.29)  # m, where the lamp stands in every scene


class ScenarioError(ValueError):
    """A scenario or scenario file that cannot be used; the message says where and why."""


@dataclass(frozen=True)
class Region:
    """An axis-aligned rectangle of the table (m, robot base frame)."""

    x: tuple[float, float]
    y: tuple[float, float]

    def contains(self, p: tuple[float, ...] | np.ndarray, tol: float = 1e-9) -> bool:
        return (
            self.x[0] - tol <= p[0] <= self.x[1] + tol
            and self.y[0] - tol <= p[1] <= self.y[1] + tol
        )

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(*self.x)), float(rng.uniform(*self.y))

    def distance(self, p: tuple[float, ...] | np.ndarray) -> float:
        """How far (m) a point of the table lies outside the rectangle; 0 inside it."""
        dx = max(self.x[0] - p[0], 0.0, p[0] - self.x[1])
        dy = max(self.y[0] - p[1], 0.0, p[1] - self.y[1])
        return math.hypot(dx, dy)


# Where targets may be. "seen" regions are the train distributions'.
TABLE = Region(x=(0.40, 0.64), y=(-0.25, 0.25))
PICK_SEEN = (Region(x=(0.40, 0.55), y=(0.12, 0.25)), Region(x=(0.40, 0.55), y=(-0.25, -0.12)))
PICK_OFFSET = (0.10, 0.0)  # the green block's offset from the red block in training
LIGHT_SEEN = (Region(x=(0.42, 0.58), y=(0.08, 0.25)), Region(x=(0.42, 0.58), y=(-0.25, -0.08)))
STACK_SEEN = Region(x=(0.45, 0.57), y=(-0.22, 0.22))
# Where each task's training scenarios put the target; a test scenario is "seen" if its
# target stands in one of these.
SEEN_REGIONS = {"pick": PICK_SEEN, "light": LIGHT_SEEN, "stack": (STACK_SEEN,)}


def is_seen(task: str, xy: tuple[float, ...]) -> bool:
    """Whether a target at ``xy`` stands where the task's training scenarios put it."""
    return any(r.contains(xy) for r in SEEN_REGIONS[task])


@dataclass(frozen=True)
class Scenario:
    """One episode's initial conditions, and what the human says and marks in it."""

    task: str
    split: str
    seed: int
    scene: Scene
    light_on: bool
    target: str  # the object the task acts on
    seen: bool  # the target lies in a region seen in training
    marked: tuple[str, ...]  # objects carrying markers (their poses are the readings b)
    prompts: tuple[str, ...]  # what the human says
    in_gripper: str = ""  # an object that starts held by the gripper

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ScenarioError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.split not in (*SPLITS, "custom"):
            raise ScenarioError(f"split must be one of {(*SPLITS, 'custom')}, got {self.split!r}")
        names = {o.name for o in self.scene.objects}
        for what, value in (("target", (self.target,)), ("marked", self.marked)):
            missing = [n for n in value if n not in names]
            if missing:
                raise ScenarioError(f"scenario {what} {missing} not among the scene's objects")
        if self.in_gripper and self.in_gripper not in names:
            raise ScenarioError(f"scenario in_gripper {self.in_gripper!r} not in the scene")
        if not self.prompts:
            raise ScenarioError("scenario needs at least one prompt")

    @property
    def marker_dim(self) -> int:
        return 6 * len(self.marked)

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "split": self.split,
            "seed": self.seed,
            "light_on": self.light_on,
            "target": self.target,
            "seen": self.seen,
            "marked": list(self.marked),
            "prompts": list(self.prompts),
            "in_gripper": self.in_gripper,
            "scene": json.loads(self.scene.to_json()),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @classmethod
    def from_dict(cls, doc: Any, where: str = "scenario") -> Scenario:
        if not isinstance(doc, dict):
            raise ScenarioError(f"{where}: must be a JSON object")
        required = {"task", "scene", "light_on", "target", "marked", "prompts"}
        missing = sorted(required - set(doc))
        if missing:
            raise ScenarioError(f"{where}: missing fields {missing}")
        known = required | {"split", "seed", "seen", "in_gripper"}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise ScenarioError(f"{where}: unknown fields {unknown}")
        for key, kind in (("light_on", bool), ("seen", bool), ("seed", int)):
            if key in doc and not isinstance(doc[key], kind):
                raise ScenarioError(f"{where}: {key} must be {kind.__name__}, got {doc[key]!r}")
        for key in ("marked", "prompts"):
            if not isinstance(doc[key], list) or not all(isinstance(v, str) for v in doc[key]):
                raise ScenarioError(f"{where}: {key} must be a list of strings")
        try:
            scene = Scene.from_dict(doc["scene"])
            return cls(
                task=doc["task"],
                split=doc.get("split", "custom"),
                seed=doc.get("seed", 0),
                scene=scene,
                light_on=doc["light_on"],
                target=doc["target"],
                seen=doc.get("seen", False),
                marked=tuple(doc["marked"]),
                prompts=tuple(doc["prompts"]),
                in_gripper=doc.get("in_gripper", ""),
            )
        except (SceneError, ScenarioError) as exc:
            raise ScenarioError(f"{where}: {exc}") from None

    @classmethod
    def from_json(cls, text: str) -> Scenario:
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"scenario is not valid JSON: {exc}") from None


def save_scenarios(path: Path, scenarios: list[Scenario]) -> None:
    doc = {"format": SCENARIO_FORMAT, "scenarios": [s.to_dict() for s in scenarios]}
    Path(path).write_text(json.dumps(doc, indent=1))


def load_scenarios(path: Path) -> list[Scenario]:
    """Read and validate a scenario file; errors name the file and the scenario index."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("scenarios"), list):
        raise ScenarioError(f'{path}: expected {{"format": 1, "scenarios": [...]}}')
    if doc.get("format") != SCENARIO_FORMAT:
        raise ScenarioError(
            f"{path}: format {doc.get('format')!r}, this version reads {SCENARIO_FORMAT}"
        )
    out = [
        Scenario.from_dict(s, where=f"{path} scenario {i}") for i, s in enumerate(doc["scenarios"])
    ]
    if not out:
        raise ScenarioError(f"{path}: holds no scenarios")
    return out


# ---------------------------------------------------------------- sampling


def _block(
    name: str,
    xy: tuple[float, float],
    rgba: tuple,
    rng: np.random.Generator,
    category: str = "block",
) -> ObjectSpec:
    return ObjectSpec(
        name,
        position=(xy[0], xy[1], BLOCK / 2),
        yaw=float(rng.uniform(-math.pi / 4, math.pi / 4)),
        rgba=rgba,
        category=category,
    )


YELLOW = (0.9, 0.85, 0.1, 1)
RED = (0.85, 0.1, 0.1, 1)


def _ball(name: str, xy: tuple[float, float], rgba: tuple = YELLOW) -> ObjectSpec:
    return ObjectSpec(
        name,
        shape="sphere",
        size=(BLOCK,) * 3,
        position=(xy[0], xy[1], BLOCK / 2),
        rgba=rgba,
        category="ball",
    )


def _lamp(light_on: bool) -> tuple[ObjectSpec, ...]:
    return (
        ObjectSpec(
            "lamp post",
            shape="cylinder",
            size=(0.02, 0.02, 0.16),
            position=(*LAMP_XY, 0.08),
            rgba=(0.3, 0.3, 0.3, 1),
            mass=0.0,
            category="post",
        ),
        ObjectSpec(
            BULB,
            shape="sphere",
            size=(0.06, 0.06, 0.06),
            position=(*LAMP_XY, 0.19),
            rgba=LIGHT_ON_RGBA if light_on else LIGHT_OFF_RGBA,
            mass=0.0,
            category="light bulb",
        ),
    )


def _button(name: str, xy: tuple[float, float], rgba: tuple) -> ObjectSpec:
    return ObjectSpec(
        name,
        shape="cylinder",
        size=(0.07, 0.07, BUTTON_HEIGHT),
        position=(xy[0], xy[1], BUTTON_HEIGHT / 2),
        rgba=rgba,
        mass=0.0,
        category="button",
    )


class _Placer:
    """Rejection sampling of table positions that keep MIN_GAP from each other."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.taken: list[tuple[float, float]] = []

    def ok(self, xy: tuple[float, float], gap: float = MIN_GAP) -> bool:
        return TABLE.contains(xy) and all(math.dist(xy, t) >= gap for t in self.taken)

    def take(self, xy: tuple[float, float]) -> tuple[float, float]:
        self.taken.append(xy)
        return xy

    def sample(self, region: Region = TABLE, gap: float = MIN_GAP) -> tuple[float, float]:
        for _ in range(1000):
            xy = region.sample(self.rng)
            if self.ok(xy, gap):
                return self.take(xy)
        raise RuntimeError("could not place an object: the table is too crowded")


# A red ball shares the table: the prompts name the block's shape, as a person would.
PICK_PROMPTS = ("pick up the red block", "grab the red block", "lift the red block off the table")
LIGHT_PROMPTS = (
    (
        "press the green button if the light is on, the blue button if it is off",
        "look at the light bulb",
    ),
    ("push the green or the blue button depending on the lamp", "watch the bulb"),
)
STACK_PROMPTS = (
    (
        "put the red block on the blue block if the light is on, else on the pink block",
        "look at the light bulb",
    ),
    ("stack it on the blue or the pink block depending on the lamp", "watch the bulb"),
)


def _pick(split: str, seed: int, rng: np.random.Generator) -> Scenario:
    light_on = bool(rng.integers(2))
    place = _Placer(rng)
    place.take(LAMP_XY)
    if split == "train":
        for _ in range(1000):
            red = PICK_SEEN[int(rng.integers(2))].sample(rng)
            green = (red[0] + PICK_OFFSET[0], red[1] + PICK_OFFSET[1])
            if place.ok(red) and place.ok(green, gap=PICK_OFFSET[0] - 1e-6):
                break
        place.take(red)
        place.take(green)
    else:
        red = place.sample()
        green = place.sample()
    objects = (
        _block("red block", red, RED, rng),
        _block("green block", green, (0.1, 0.7, 0.2, 1), rng),
        _block("blue block", place.sample(), (0.1, 0.2, 0.85, 1), rng),
        _ball("red ball", place.sample(), RED),
        *_lamp(light_on),
    )
    seen = is_seen("pick", red)
    return Scenario(
        task="pick",
        split=split,
        seed=seed,
        scene=Scene(objects=objects, name=f"pick-{split}-{seed}"),
        light_on=light_on,
        target="red block",
        seen=seen,
        marked=("red block",),
        prompts=(PICK_PROMPTS[int(rng.integers(len(PICK_PROMPTS)))],),
    )


def _toy_rgba(split: str, light_on: bool, rng: np.random.Generator) -> tuple:
    on = light_on if split == "train" else bool(rng.integers(2))
    return TOY_ON_RGBA if on else TOY_OFF_RGBA


def _light(split: str, seed: int, rng: np.random.Generator) -> Scenario:
    light_on = bool(rng.integers(2))
    place = _Placer(rng)
    place.take(LAMP_XY)
    if split == "train":
        green_side = int(rng.integers(2))
        green = place.sample(LIGHT_SEEN[green_side])
        blue = place.sample(LIGHT_SEEN[1 - green_side])
    else:
        green = place.sample(gap=0.14)
        blue = place.sample(gap=0.14)
    target = "green button" if light_on else "blue button"
    objects = (
        _button("green button", green, (0.1, 0.75, 0.2, 1)),
        _button("blue button", blue, (0.1, 0.2, 0.85, 1)),
        _block("toy block", place.sample(), _toy_rgba(split, light_on, rng), rng),
        _block("red block", place.sample(), (0.85, 0.1, 0.1, 1), rng),
        *_lamp(light_on),
    )
    target_xy = green if light_on else blue
    return Scenario(
        task="light",
        split=split,
        seed=seed,
        scene=Scene(objects=objects, name=f"light-{split}-{seed}"),
        light_on=light_on,
        target=target,
        seen=is_seen("light", target_xy),
        marked=("green button", "blue button"),
        prompts=LIGHT_PROMPTS[int(rng.integers(len(LIGHT_PROMPTS)))],
    )


def _stack(split: str, seed: int, rng: np.random.Generator) -> Scenario:
    light_on = bool(rng.integers(2))
    place = _Placer(rng)
    place.take(LAMP_XY)
    region = STACK_SEEN if split == "train" else TABLE
    blue = place.sample(region, gap=0.12)
    pink = place.sample(region, gap=0.12)
    target = "blue block" if light_on else "pink block"
    objects = (
        _block(
            "red block", (0.31, 0.0), (0.85, 0.1, 0.1, 1), rng
        ),  # moved into the gripper at reset
        _block("blue block", blue, (0.1, 0.2, 0.85, 1), rng),
        _block("pink block", pink, (1.0, 0.45, 0.7, 1), rng),
        _block("toy block", place.sample(), _toy_rgba(split, light_on, rng), rng),
        _ball("yellow ball", place.sample()),
        *_lamp(light_on),
    )
    return Scenario(
        task="stack",
        split=split,
        seed=seed,
        scene=Scene(objects=objects, name=f"stack-{split}-{seed}"),
        light_on=light_on,
        target=target,
        seen=is_seen("stack", blue if light_on else pink),
        marked=("blue block", "pink block"),
        prompts=STACK_PROMPTS[int(rng.integers(len(STACK_PROMPTS)))],
        in_gripper="red block",
    )


_SAMPLERS = {"pick": _pick, "light": _light, "stack": _stack}


def sample_scenario(task: str, split: str, seed: int) -> Scenario:
    """Draw one scenario; the same (task, split, seed) always gives the same scenario."""
    if task not in TASKS:
        raise ScenarioError(f"task must be one of {TASKS}, got {task!r}")
    if split not in SPLITS:
        raise ScenarioError(f"split must be one of {SPLITS}, got {split!r}")
    salt = (TASKS.index(task) + 1) * 1_000_003 + SPLITS.index(split) * 7919
    rng = np.random.default_rng([seed, salt])
    return _SAMPLERS[task](split, seed, rng)


def scenario_set(task: str, split: str, seed: int, n: int) -> list[Scenario]:
    """``n`` scenarios with consecutive seeds from ``seed``."""
    return [sample_scenario(task, split, seed + i) for i in range(n)]


def place_scenario(world: World, scenario: Scenario) -> None:
    """Load a scenario's scene, home the arm, and put a held object between the fingers."""
    world.load_scene(scenario.scene)
    world.reset_arm(HOME_Q, gripper_open=not scenario.in_gripper)
    if scenario.in_gripper:
        pos, _ = world.link_pose(GRASP_LINK)
        _, yaw = world.grasp_pose()
        body = world.objects[scenario.in_gripper]
        pb.resetBasePositionAndOrientation(
            body,
            pos + np.array([0.0, 0.0, 0.01]),
            pb.getQuaternionFromEuler((0, 0, yaw)),
            physicsClientId=world.client,
        )
        for j in FINGER_JOINTS:
            pb.resetJointState(world.robot, j, BLOCK / 2, 0.0, physicsClientId=world.client)
        world.command(np.zeros(N_JOINTS), gripper_closed=True)
        for _ in range(24):
            world.step()


# ---------------------------------------------------------------- success


@dataclass
class SuccessDetector:
    """Decides, from the simulator's ground truth, whether the task is solved.

    ``update`` is called every control step; a task that can fail irrecoverably (pressing
    the wrong button) stays failed.
    """

    scenario: Scenario
    failed: bool = False
    succeeded: bool = False
    _released: bool = field(default=False, repr=False)

    def update(self, world: World) -> bool:
        if self.succeeded or self.failed:
            return self.succeeded
        task = self.scenario.task
        if task == "pick":
            self.succeeded = _picked(world, "red block")
        elif task == "light":
            pressed = [b for b in ("green button", "blue button") if _pressed(world, b)]
            if pressed:
                self.succeeded = pressed == [self.scenario.target]
                self.failed = not self.succeeded
        else:
            self.succeeded = _stacked(world, "red block", self.scenario.target)
        return self.succeeded


def _picked(world: World, name: str) -> bool:
    pos, _ = world.object_pose(name)
    lifted = pos[2] - BLOCK / 2 >= LIFT_HEIGHT
    held = all(world.in_contact(name, link) for link in FINGER_JOINTS)
    return bool(lifted and held)


def _pressed(world: World, button: str) -> bool:
    tip, _ = world.grasp_pose()
    pos, _ = world.object_pose(button)
    return bool(math.dist(tip[:2], pos[:2]) < 0.035 and tip[2] < BUTTON_HEIGHT + 0.025)


def _stacked(world: World, top: str, bottom: str) -> bool:
    a, _ = world.object_pose(top)
    b, _ = world.object_pose(bottom)
    on_top = math.dist(a[:2], b[:2]) < 0.03 and abs((a[2] - b[2]) - BLOCK) < 0.012
    released = not any(world.in_contact(top, link) for link in FINGER_JOINTS)
    return bool(on_top and released)
