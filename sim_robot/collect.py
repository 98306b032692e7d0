"""``civil-collect``: record demonstrations (and play data) with markers and language.

    civil-collect --task pick --episodes 40 --out data/pick.hdf5 [--play 40] [--seed S]
                  [--split train] [--scenarios FILE] [--append]

Runs the scripted expert in the simulator in-process (as fast as it computes), keeps the
successful episodes, and writes every step's images, state x, action u, marker readings b,
the boxes of the task-relevant objects and the masks built from them (see civil.dataset.format).
The task-relevant objects are the ones the prompts name (grounded with a sentence-embedding
model) plus the objects the markers sit on.

The expert's executed actions carry a small random perturbation (``--action-noise``, joint
velocity noise that drifts over a few steps), while the actions recorded are the expert's
own: the demonstrations then show how the expert corrects a deviation, which a policy
needs to recover from its own errors (the DART recipe). A human teleoperator's
demonstrations hold such corrections naturally; a scripted expert's perfect paths do not.

An episode ends when the task succeeds, or a few control steps after (``--tail-steps``;
the task's default from ``SUCCESS_TAIL``), the expert going on as a teleoperator goes on a
moment before stopping the recording. Stack's success is the release itself: ended there,
a demonstration holds one frame of the gripper opening, too few for a policy to learn when
to let go.

One collector at a time writes a file: it holds the dataset's lock
(``<out>.writer.lock``) from before it reads what an appended file holds until the file is
consolidated, and a second ``civil-collect`` on the same ``--out`` is refused with one line.

Play episodes put the task's objects in new places (drawn from the test distribution, with
seeds no evaluation uses) and record observations, markers and masks, but no actions.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from civil.dataset.annotate import (
    boxes,
    marker_readings,
    mask_from_boxes,
    nearest_objects,
    visible,
)
from civil.dataset.format import (
    CameraInfo,
    Dataset,
    DatasetError,
    DatasetLock,
    DatasetMeta,
    DatasetWriter,
    Episode,
)
from civil.runtime.limits import FRANKA, N_JOINTS
from civil.sim_robot.env import Observation, SimEnv
from civil.sim_robot.expert import JOINT_SPEED_CAP, ScriptedExpert
from civil.sim_robot.tasks import (
    SPLITS,
    TASKS,
    Scenario,
    ScenarioError,
    load_scenarios,
    sample_scenario,
)
from civil.sim_robot.world import (
    EGO_CAMERA,
    STATIC_CAMERA,
    hand_from_ego_camera,
    static_camera_pose,
)

log = logging.getLogger(__name__)

PLAY_SEED_OFFSET = 1_000_000  # play scenarios never share seeds with evaluation scenarios
MAX_STEPS = 150  # control steps per episode (15 s at 10 Hz)
ACTION_NOISE = 0.0  # rad/s, stationary std of the executed-action perturbation per joint
NOISE_CORRELATION = 0.7  # per control step: the perturbation drifts over about 0.3 s
NOISE_FADE_M = 0.08  # the perturbation fades out within this distance of each waypoint
# Control steps recorded after the task succeeds, per task. Stack succeeds the moment the
# gripper lets go, so its demonstrations keep the expert's wait with the gripper open (it
# waits 6 steps). Pick closes the gripper well before it succeeds and light never moves it:
# they end at success, as their published results were collected.
SUCCESS_TAIL = {"pick": 0, "light": 0, "stack": 5}


class ActionNoise:
    """A first-order autoregressive perturbation of the joint velocities, per episode."""

    def __init__(self, std: float, seed: int, correlation: float = NOISE_CORRELATION) -> None:
        self.std = std
        self.rho = correlation
        self.rng = np.random.default_rng(seed)
        self.value = np.zeros(N_JOINTS)
        self.cap = FRANKA.dq_max * JOINT_SPEED_CAP  # the expert's own cap

    def __call__(self, action: np.ndarray, distance: float) -> np.ndarray:
        """The action to execute for the expert's ``action`` (which is what gets recorded),
        ``distance`` m from its waypoint: the perturbation fades out near a waypoint, so that
        grasps and presses stay precise, and the arm is left still where the expert holds it
        still (a gripper closing)."""
        kick = self.rng.normal(0.0, self.std, N_JOINTS) * np.sqrt(1 - self.rho**2)
        self.value = self.rho * self.value + kick
        if self.std == 0 or not np.any(action[:N_JOINTS]):
            return action
        out = action.copy()
        fade = min(1.0, distance / NOISE_FADE_M)
        out[:N_JOINTS] = np.clip(action[:N_JOINTS] + fade * self.value, -self.cap, self.cap)
        return out


@dataclass(frozen=True)
class CollectConfig:
    task: str
    out: Path
    episodes: int = 40
    play: int = 0
    seed: int = 0
    split: str = "train"
    scenarios: Path | None = None
    append: bool = False
    control_hz: float = 10.0
    max_steps: int = MAX_STEPS
    action_noise: float = ACTION_NOISE
    # Whether the masked images y' keep the robot's own body (it is no distractor: its pose
    # is the state). Off, as in the paper: on pick it measured 0.64 against 0.76 (RESULTS.md).
    keep_robot: bool = False
    tail_steps: int | None = None  # after success; None: the task's SUCCESS_TAIL
    progress: bool = True

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"CollectConfig.task must be one of {TASKS}, got {self.task!r}")
        if self.split not in SPLITS:
            raise ValueError(f"CollectConfig.split must be one of {SPLITS}, got {self.split!r}")
        if self.episodes < 0 or self.play < 0:
            raise ValueError(
                f"CollectConfig.episodes and play must be >= 0, got {self.episodes}, {self.play}"
            )
        if not (np.isfinite(self.action_noise) and self.action_noise >= 0):
            raise ValueError(
                f"CollectConfig.action_noise must be >= 0 rad/s, got {self.action_noise}"
            )
        if self.max_steps <= 0:
            raise ValueError(f"CollectConfig.max_steps must be positive, got {self.max_steps}")
        if self.tail_steps is not None and self.tail_steps < 0:
            raise ValueError(f"CollectConfig.tail_steps must be >= 0, got {self.tail_steps}")

    @property
    def tail(self) -> int:
        """Control steps recorded after the task succeeds."""
        return SUCCESS_TAIL[self.task] if self.tail_steps is None else self.tail_steps


@dataclass
class CollectReport:
    demos: int = 0
    play: int = 0
    attempts: int = 0
    failures: int = 0
    steps: int = 0
    seconds: float = 0.0
    wanted: int = 0


class Annotator:
    """Turns a scenario's prompts and markers into the relevant-object set, then annotates
    each frame with marker readings, boxes and masks."""

    def __init__(
        self, ground: Callable[[list[str], Scenario], tuple[str, ...]], keep_robot: bool = False
    ) -> None:
        self._ground = ground
        self.keep_robot = keep_robot
        self._static_pose = static_camera_pose()

    def relevant(self, env: SimEnv, scenario: Scenario) -> tuple[str, ...]:
        named = set(self._ground(list(scenario.prompts), scenario))
        objects = {n: env.world.object_pose(n)[0] for n in env.world.objects}
        marker_positions = [objects[n] for n in scenario.marked]
        named.update(nearest_objects(marker_positions, objects))
        return tuple(sorted(named))

    def frame(
        self,
        env: SimEnv,
        obs,
        scenario: Scenario,
        relevant: tuple[str, ...],
        box_order: tuple[str, ...],
    ) -> dict[str, np.ndarray]:
        world = env.world
        marked_ids = [world.objects[n] for n in scenario.marked]
        b = marker_readings(
            [world.object_pose(n) for n in scenario.marked],
            visible(obs.static_seg, marked_ids),
            self._static_pose,
        )
        rel_ids = [world.objects[n] for n in relevant if n in world.objects]
        order_ids = [world.objects.get(n, -2) for n in box_order]
        static_boxes = boxes(obs.static_seg, order_ids)
        ego_boxes = boxes(obs.ego_seg, order_ids)
        return {
            "markers": b,
            "static_boxes": static_boxes,
            "ego_boxes": ego_boxes,
            "static_mask": self._mask(obs.static_seg, rel_ids, world.robot),
            "ego_mask": self._mask(obs.ego_seg, rel_ids, world.robot),
        }

    def _mask(self, seg: np.ndarray, rel_ids: list[int], robot: int) -> np.ndarray:
        mask = mask_from_boxes(seg.shape, boxes(seg, rel_ids))
        if self.keep_robot:
            mask[seg == robot] = 1
        return mask


def run_episode(
    env: SimEnv,
    scenario: Scenario,
    annotator: Annotator,
    box_order: tuple[str, ...],
    max_steps: int,
    record_actions: bool,
    noise: ActionNoise | None = None,
    controller: Callable[[Observation], np.ndarray] | None = None,
    tail_steps: int = 0,
) -> tuple[Episode, bool]:
    """Run the expert on one scenario; return the recorded episode and whether it succeeded
    (within ``max_steps``). With ``noise`` the executed actions are perturbed; the recorded
    ones are the expert's. After success it records ``tail_steps`` more steps, then ends.

    ``controller`` drives the robot in the expert's place: called with each observation,
    it returns the action u (7 joint velocities, the gripper command) that is executed and,
    with ``record_actions``, recorded. Frames are annotated alike whoever drives, so a
    policy's own rollouts become play data with markers and masks.
    """
    obs = env.reset(scenario)
    relevant = annotator.relevant(env, scenario)
    expert = ScriptedExpert(env.world, scenario, env.control_hz) if controller is None else None
    if noise is not None and expert is None:
        raise ValueError("action noise fades near the expert's waypoints; a controller has none")
    rows: dict[str, list[np.ndarray]] = {k: [] for k in Episode.OBS_KEYS}
    actions: list[np.ndarray] = []
    success = False
    tail = None  # steps still to record once the task has succeeded
    while tail is not None or len(actions) < max_steps:
        u = expert.act() if expert is not None else np.asarray(controller(obs), np.float32)
        rows["state"].append(obs.state)
        rows["static_image"].append(obs.static)
        rows["ego_image"].append(obs.ego)
        rows["ego_pose"].append(obs.ego_pose.astype(np.float32))
        for k, v in annotator.frame(env, obs, scenario, relevant, box_order).items():
            rows[k].append(v)
        actions.append(u.astype(np.float32))
        env.step(u if noise is None else noise(u, expert.distance))
        if tail is None and env.success():
            success, tail = True, tail_steps
        elif tail is not None:
            tail -= 1
        if tail == 0 or env.failed:
            break
        obs = env.observe()
    episode = Episode(
        **{k: np.stack(v) for k, v in rows.items()},
        actions=np.stack(actions) if record_actions else None,
        attrs={
            "scenario": scenario.to_json(),
            "prompts": list(scenario.prompts),
            "relevant": list(relevant),
            "seen": scenario.seen,
            "success": success,
        },
    )
    return episode, success


def dataset_meta(
    task: str, control_hz: float, marked: tuple[str, ...], relevant: tuple[str, ...]
) -> DatasetMeta:
    return DatasetMeta(
        task=task,
        frame_rate_hz=control_hz,
        cameras={
            "static": CameraInfo(
                STATIC_CAMERA.width,
                STATIC_CAMERA.height,
                STATIC_CAMERA.intrinsics().tolist(),
                static_camera_pose().tolist(),
            ),
            "ego": CameraInfo(
                EGO_CAMERA.width,
                EGO_CAMERA.height,
                EGO_CAMERA.intrinsics().tolist(),
                None,
                hand_from_ego_camera().tolist(),
            ),
        },
        marked=marked,
        relevant=relevant,
    )


def _scenario_stream(config: CollectConfig, start: int) -> Iterator[tuple[int, Scenario]]:
    """(source index, scenario) pairs from ``start``: indices into the scenario file, or
    seeds of the chosen split."""
    if config.scenarios is not None:
        scenarios = load_scenarios(config.scenarios)
        wrong = [s.task for s in scenarios if s.task != config.task]
        if wrong:
            raise ScenarioError(
                f"{config.scenarios}: holds {wrong[0]!r} scenarios, --task is {config.task!r}"
            )
        yield from list(enumerate(scenarios))[start:]
        return
    index = start
    while True:
        yield index, sample_scenario(config.task, config.split, index)
        index += 1


def _resume_points(path: Path) -> tuple[int, int]:
    """The next demo and play source indices after what an existing dataset holds."""
    with Dataset(path) as ds:
        out = []
        for play in (False, True):
            used = [int(ds.group(n, play).attrs.get("source_index", -1)) for n in ds.names(play)]
            out.append(max(used, default=-1) + 1)
        return out[0], out[1]


def collect(
    config: CollectConfig,
    ground: Callable[[list[str], Scenario], tuple[str, ...]],
    lock: DatasetLock | None = None,
) -> CollectReport:
    """Record until the file holds ``config.episodes`` demonstrations and ``config.play``
    play episodes (counting what an appended file already had).

    The dataset's lock is held for the whole collection: ``lock``, held, if the caller
    took it (and releases it), else one taken and released here."""
    if lock is None:
        with DatasetLock(config.out) as own:
            return collect(config, ground, own)
    from tqdm import tqdm  # noqa: PLC0415

    report = CollectReport()
    t0 = time.perf_counter()
    demo_start = 0 if config.scenarios is not None else config.seed
    play_start = config.seed + PLAY_SEED_OFFSET
    if config.append and config.out.exists():
        used_demo, used_play = _resume_points(config.out)
        demo_start, play_start = max(demo_start, used_demo), max(play_start, used_play)
    demos = _scenario_stream(config, demo_start)
    reference = next(_scenario_stream(config, 0))[1]
    env = SimEnv(control_hz=config.control_hz, render=True)
    annotator = Annotator(ground, config.keep_robot)
    try:
        env.reset(reference)
        box_order = annotator.relevant(env, reference)
        meta = dataset_meta(config.task, config.control_hz, reference.marked, box_order)
        writer = DatasetWriter(config.out, meta, append=config.append, lock=lock)
        have_demos, have_play = writer.counts
        report.wanted = max(0, config.episodes - have_demos)
        want_play = max(0, config.play - have_play)
        interrupted = False

        def record(scenario: Scenario, index: int, demo: bool) -> tuple[Episode, bool]:
            """One episode of the expert, its attributes set (how it was made)."""
            episode, ok = run_episode(
                env,
                scenario,
                annotator,
                box_order,
                config.max_steps,
                record_actions=demo,
                noise=ActionNoise(config.action_noise, seed=index),
                tail_steps=config.tail,
            )
            episode.attrs["source_index"] = index
            episode.attrs["tail_steps"] = config.tail
            episode.attrs["action_noise"] = config.action_noise
            episode.attrs["robot_in_mask"] = config.keep_robot
            return episode, ok

        try:
            with tqdm(
                total=report.wanted,
                desc=f"{config.task} demos",
                unit="ep",
                disable=not config.progress,
            ) as bar:
                max_attempts = 2 * report.wanted + 10
                while report.demos < report.wanted and report.attempts < max_attempts:
                    try:
                        index, scenario = next(demos)
                    except StopIteration:
                        log.warning("scenario file exhausted after %d episodes", report.demos)
                        break
                    report.attempts += 1
                    episode, ok = record(scenario, index, demo=True)
                    if not ok:
                        report.failures += 1
                        log.info("expert failed on %s scenario %d; skipped", scenario.task, index)
                        continue
                    writer.add(episode)
                    report.demos += 1
                    report.steps += len(episode)
                    bar.update(1)
                    bar.set_postfix(steps=report.steps, failed=report.failures)
            with tqdm(
                total=want_play, desc=f"{config.task} play", unit="ep", disable=not config.progress
            ) as bar:
                index = play_start
                while report.play < want_play:
                    scenario = sample_scenario(config.task, "test", index)
                    episode, _ = record(scenario, index, demo=False)
                    index += 1
                    writer.add(episode, play=True)
                    report.play += 1
                    report.steps += len(episode)
                    bar.update(1)
        except KeyboardInterrupt:
            interrupted = True
        writer.consolidate()
        if interrupted:
            raise KeyboardInterrupt
    finally:
        env.close()
        report.seconds = time.perf_counter() - t0
    return report


def packaged_grounder() -> Callable[[list[str], Scenario], tuple[str, ...]]:
    """Ground prompts with the sentence-embedding model shipped in a PyPI package."""
    from civil.dataset.language import Grounder, LibraryObject  # noqa: PLC0415

    grounder = Grounder()

    def ground(prompts: list[str], scenario: Scenario) -> tuple[str, ...]:
        library = [
            LibraryObject(o.name, o.category or o.shape, o.rgba) for o in scenario.scene.objects
        ]
        return grounder.relevant_objects(prompts, library)

    return ground


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="civil-collect",
        description="Record demonstrations with markers and language in the simulator.",
    )
    p.add_argument("--task", required=True, choices=TASKS)
    p.add_argument("--episodes", type=int, default=40, help="successful demonstrations to record")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write")
    p.add_argument("--play", type=int, default=0, help="play episodes (no actions) to record")
    p.add_argument("--seed", type=int, default=0, help="first scenario seed")
    p.add_argument("--split", choices=SPLITS, default="train", help="scenario distribution")
    p.add_argument("--scenarios", type=Path, help="a scenario file instead of --split/--seed")
    p.add_argument("--append", action="store_true", help="continue an existing file")
    p.add_argument(
        "--action-noise",
        type=float,
        default=ACTION_NOISE,
        metavar="RAD_S",
        help="std of the perturbation of the executed joint velocities (0: none); "
        "the recorded actions are the expert's own",
    )
    p.add_argument(
        "--keep-robot",
        action="store_true",
        help="keep the robot's own body in the masked images y' (default: masked out)",
    )
    p.add_argument(
        "--tail-steps",
        type=int,
        metavar="N",
        help="control steps recorded after the task succeeds (default: the task's, "
        + ", ".join(f"{t} {n}" for t, n in SUCCESS_TAIL.items())
        + ")",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        config = CollectConfig(
            task=args.task,
            out=args.out,
            episodes=args.episodes,
            play=args.play,
            seed=args.seed,
            split=args.split,
            scenarios=args.scenarios,
            append=args.append,
            action_noise=args.action_noise,
            keep_robot=args.keep_robot,
            tail_steps=args.tail_steps,
            progress=not args.no_progress,
        )
        if config.scenarios is not None:
            load_scenarios(config.scenarios)  # validate before loading any model
        with DatasetLock(config.out) as lock:  # a second collector refused before it too
            report = collect(config, packaged_grounder(), lock)
    except KeyboardInterrupt:
        print(
            f"civil-collect: interrupted; {args.out} holds the episodes completed so far (--append continues it)",
            file=sys.stderr,
        )
        return 130
    except (DatasetError, ScenarioError, ValueError, OSError) as exc:
        print(f"civil-collect: {exc}", file=sys.stderr)
        return 2
    rate = report.steps / report.seconds if report.seconds else 0.0
    print(
        f"{args.out}: {report.demos} demonstrations, {report.play} play episodes, {report.steps} steps "
        f"in {report.seconds:.1f} s ({rate:.1f} steps/s); expert failures {report.failures}/{report.attempts}"
    )
    if report.demos < report.wanted:
        print(
            f"civil-collect: only {report.demos} of {report.wanted} demonstrations succeeded",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
