"""Collection throughput per task, and the scripted experts' success rates.

    python bench/bench_collect.py [--episodes 10] [--expert-episodes 100] [--json]

Throughput: ``civil-collect``'s own code path (simulator in-process, both cameras
rendered, markers, boxes and masks annotated, language grounded, episodes written to a
crash-safe HDF5 file) for ``--episodes`` demonstrations of each task, timed end to end
after the language model is loaded. Expert success: the scripted expert alone (no
rendering) on ``--expert-episodes`` train and test scenarios of each task.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from civil.sim_robot.collect import CollectConfig, collect, packaged_grounder
from civil.sim_robot.env import SimEnv
from civil.sim_robot.expert import ScriptedExpert
from civil.sim_robot.tasks import TASKS, scenario_set


def expert_rate(task: str, split: str, n: int) -> float:
    env = SimEnv(render=False)
    ok = 0
    try:
        for s in scenario_set(task, split, 10_000, n):
            env.reset(s)
            expert = ScriptedExpert(env.world, s)
            for _ in range(150):
                env.step(expert.act())
                if env.success() or env.failed:
                    break
            ok += env.success()
    finally:
        env.close()
    return ok / n


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--expert-episodes", type=int, default=100)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    t0 = time.perf_counter()
    ground = packaged_grounder()
    load_s = time.perf_counter() - t0
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for task in TASKS:
            report = collect(
                CollectConfig(
                    task=task,
                    out=Path(tmp) / f"{task}.hdf5",
                    episodes=args.episodes,
                    progress=False,
                ),
                ground,
            )
            results[task] = {
                "steps_per_s": report.steps / report.seconds,
                "episodes_per_min": 60 * report.demos / report.seconds,
                "steps_per_episode": report.steps / max(1, report.demos),
                "expert_failures_during_collection": report.failures,
                "expert_success_train": expert_rate(task, "train", args.expert_episodes),
                "expert_success_test": expert_rate(task, "test", args.expert_episodes),
            }
    print(f"language model load: {load_s:.1f} s (once per collection run)")
    print(
        f"{'task':<8}{'steps/s':>10}{'episodes/min':>14}{'steps/ep':>10}{'expert train':>14}{'expert test':>13}"
    )
    for task, r in results.items():
        print(
            f"{task:<8}{r['steps_per_s']:>10.1f}{r['episodes_per_min']:>14.1f}{r['steps_per_episode']:>10.1f}"
            f"{r['expert_success_train']:>14.2f}{r['expert_success_test']:>13.2f}"
        )
    if args.json:
        print(
            json.dumps(
                {
                    "episodes": args.episodes,
                    "expert_episodes": args.expert_episodes,
                    "model_load_s": load_s,
                    "results": results,
                }
            )
        )


if __name__ == "__main__":
    main()
