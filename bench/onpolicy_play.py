"""Play data from a policy's own rollouts: the frames the expert never shows, annotated.

    python bench/onpolicy_play.py MODEL_DIR DATA.hdf5 --out NEW.hdf5 [--episodes 40]
                                  [--seed S] [--max-steps 200]

Phase 2 teaches the causal encoders to reproduce, from plain images, the features of the
masked images; its frames come from the expert's demonstrations and play. A policy's own
rollouts show scenes the expert's never do (the hand beside the block, the fingers over
it), and there the encoders are least tested. This copies DATA.hdf5 to NEW.hdf5 and
appends ``--episodes`` play episodes in which the exported model drives the simulated robot
(in-process, the runtime's onnxruntime sessions and gripper hysteresis, as
bench/distractor.py runs it). Every frame is annotated as civil-collect annotates play: the
marker readings, the boxes and masks of the task-relevant objects.

The scenarios are drawn like civil-collect's play (the test distribution), with seeds no
collection and no evaluation uses: ROLLOUT_SEED_OFFSET + S + i, where S is the dataset's
collection seed (its first demonstration's source index) unless ``--seed`` is given.
Then train phase 2 anew on the larger pool, for example

    civil-train NEW.hdf5 --phase2-from civil.pt --play 80

On pick (three seeds, 40 rollouts each) that shrank the causal encoders' worst errors on
the policy's frames but did not raise success: there the phase-1 encoder phase 2 copies
is itself 2-3 cm off (docs/RESULTS.md, eighteenth round). ``bench/feature_error.py``
reports the rollout frames apart.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from civil.dataset.format import Dataset, DatasetError, DatasetWriter
from civil.runtime.controller import Gripper
from civil.runtime.policy import ModelOutputError, PolicyRunner
from civil.sim_robot.collect import PLAY_SEED_OFFSET, Annotator, packaged_grounder, run_episode
from civil.sim_robot.env import Observation, SimEnv
from civil.sim_robot.tasks import sample_scenario

ROLLOUT_SEED_OFFSET = 2 * PLAY_SEED_OFFSET  # beside the expert's play seeds, never on them
MAX_STEPS = 200  # 20 s at 10 Hz, the runtime's episode limit


class PolicyDriver:
    """The exported model as run_episode's controller: observation in, action u out."""

    def __init__(self, runner: PolicyRunner) -> None:
        self.runner = runner
        self.gripper = Gripper()

    def reset(self) -> None:
        self.runner.reset()
        self.gripper = Gripper()

    def __call__(self, obs: Observation) -> np.ndarray:
        r = self.runner
        r.push(obs.state, r.encode_static(obs.static), r.encode_ego(obs.ego))
        a = r.act()
        return np.append(a[:7], float(self.gripper.update(float(a[7]))))


def collection_seed(ds: Dataset) -> int:
    names = ds.names(play=False)
    if not names:
        raise DatasetError(f"{ds.path}: no demonstrations")
    return int(ds.group(names[0]).attrs.get("source_index", 0))


def robot_in_mask(ds: Dataset) -> bool:
    """Whether the dataset's masks keep the robot (as its play episodes were recorded)."""
    for play in (True, False):
        for name in ds.names(play):
            return bool(ds.group(name, play).attrs.get("robot_in_mask", False))
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", type=Path, help="an exported model directory (civil-export)")
    p.add_argument("data", type=Path, help="the dataset the rollouts are added to (a copy)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=MAX_STEPS)
    args = p.parse_args(argv)
    if args.episodes < 1 or args.max_steps < 1:
        p.error("--episodes and --max-steps must be positive")
    if args.out.exists():
        p.error(f"{args.out} exists; choose another --out")
    try:
        runner = PolicyRunner(args.model)
        with Dataset(args.data) as ds:  # what the copy must match, read once
            meta = ds.meta
            seed = collection_seed(ds) if args.seed is None else args.seed
            keep_robot = robot_in_mask(ds)
        if runner.meta.task != meta.task:
            p.error(f"{args.model}: a {runner.meta.task} model; {args.data} holds {meta.task}")
    except (DatasetError, ValueError, OSError) as exc:
        print(f"onpolicy_play: {exc}", file=sys.stderr)
        return 2
    from tqdm import tqdm  # noqa: PLC0415

    args.out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.data, args.out)
    writer = DatasetWriter(args.out, meta, append=True)
    annotator = Annotator(packaged_grounder(), keep_robot)
    driver = PolicyDriver(runner)
    env = SimEnv(control_hz=meta.frame_rate_hz, render=True)
    t0, successes, steps = time.perf_counter(), 0, 0
    try:
        for i in tqdm(range(args.episodes), desc=f"{meta.task} rollouts", unit="ep"):
            index = ROLLOUT_SEED_OFFSET + seed + i
            driver.reset()
            episode, ok = run_episode(
                env,
                sample_scenario(meta.task, "test", index),
                annotator,
                meta.relevant,
                args.max_steps,
                record_actions=False,
                controller=driver,
            )
            episode.attrs.update(
                source_index=index,
                action_noise=0.0,
                robot_in_mask=keep_robot,
                driven_by=str(args.model),
            )
            writer.add(episode, play=True)
            successes += ok
            steps += len(episode)
        writer.consolidate()
    except ModelOutputError as exc:  # the episodes written so far stay in the file
        print(f"onpolicy_play: {args.model}: {exc}", file=sys.stderr)
        return 2
    finally:
        env.close()
    print(
        f"{args.out}: {args.episodes} rollouts of {args.model} added as play "
        f"({successes} succeeded, {steps} frames, {time.perf_counter() - t0:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
