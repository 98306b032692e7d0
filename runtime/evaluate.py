"""``civil-eval``: success rate of an exported policy on scenarios, through the full runtime.

    civil-eval --model DIR --task pick (--split test|train | --scenarios FILE) --episodes N
               [--seed S] [--retries N] [--json] [--plot PATH] [--no-progress]

It runs exactly what ``civil-run`` runs (a real driver over Zenoh, the ONNX models, the
controller) and reports the success rate overall and separately for target regions seen
and unseen in training: a table, a PNG plot, and with ``--json`` one JSON line, which
also lists each episode (scenario seed, seen or not, success, steps, and where the target
stood on the table, x y in metres) to map successes against the training regions.

A safety stop stops the arm under the jerk limits and ends the evaluation with exit
status 1, as in ``civil-run``. With ``--retries N``, an episode stopped because the machine
fell behind (stale camera frames or joint states, missed deadlines) is instead run again
from its reset, N times at most in the whole evaluation; the summary counts the retries
and their reasons. A joint the policy drove past its limit (``joint_limit``) fails that
episode once the arm is braked to rest (``ended_by`` in the episode's record) and the
evaluation goes on. Other stops (the driver lost, a signal, NaN from the model) always end
it.

A progress bar (episodes done, successes so far) runs on stderr, never on the ``--json``
line; ``--no-progress`` turns it off.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from civil.runtime.app import Summary
from civil.runtime.cli import add_run_arguments, exit_status, run_command

# Safety stops that fail the episode the policy caused them in, not the evaluation.
FAILING_STOPS = ("joint_limit",)


_TIMING = (
    "policy_tick_ms_p50",
    "policy_tick_ms_p99",
    "deadline_misses",
    "frame_to_target_ms_p50",
    "frame_to_target_ms_p99",
)


def plot(summary: Summary, path: Path, title: str) -> None:
    """A bar chart of success rates (drawn with OpenCV: the runtime carries no plotting library)."""
    s = summary.as_json()
    bars = [
        ("all", s["success_rate"], s["episodes"]),
        ("seen", s["seen_success_rate"], s["seen_episodes"]),
        ("unseen", s["unseen_success_rate"], s["unseen_episodes"]),
    ]
    w, h, left, bottom, top = 480, 320, 50, 40, 40
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, title[:60], (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    y0, y1 = h - bottom, top
    cv2.line(img, (left, y0), (w - 10, y0), (0, 0, 0), 1)
    cv2.line(img, (left, y0), (left, y1), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        y = int(y0 - frac * (y0 - y1))
        cv2.putText(
            img,
            f"{frac:.1f}",
            (10, y + 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    slot = (w - left - 20) // len(bars)
    for i, (name, rate, n) in enumerate(bars):
        x = left + 10 + i * slot
        if rate is not None:
            cv2.rectangle(
                img, (x, int(y0 - rate * (y0 - y1))), (x + slot - 30, y0), (180, 120, 40), -1
            )
            cv2.putText(
                img,
                f"{rate:.2f}",
                (x, int(y0 - rate * (y0 - y1)) - 6),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (0, 0, 0),
                1,
                cv2.LINE_AA,
            )
        cv2.putText(
            img,
            f"{name} (n={n})",
            (x, h - 15),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


class _Progress:
    """A tqdm bar over the episodes on stderr, opened when the first episode ends, so that
    a run refused before it starts prints its one line alone (none where tqdm is not
    installed: the runtime's own dependencies do not include it)."""

    def __init__(self, total: int, enabled: bool) -> None:
        self._total, self._enabled = total, enabled
        self._bar: Any = None

    def __call__(self, summary: Summary) -> None:
        if self._bar is None and self._enabled:
            try:
                from tqdm import tqdm  # noqa: PLC0415
            except ImportError:
                self._enabled = False
                return
            self._bar = tqdm(total=self._total, desc="civil-eval", unit="ep", file=sys.stderr)
        if self._bar is not None:
            self._bar.set_postfix(successes=summary.successes, refresh=False)
            self._bar.update(summary.episodes - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="civil-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_run_arguments(p)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument(
        "--plot",
        type=Path,
        help="PNG to write (default: eval-TASK-SPLIT.png here, TASK the model's unless --task)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=0,
        help="episodes stopped by a stale camera or state or missed deadlines to run again, "
        "in all (default 0: the first safety stop ends the evaluation)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = p.parse_args(argv)
    args.fail_episode_on = FAILING_STOPS
    progress = _Progress(args.episodes, enabled=not args.no_progress)
    try:
        code, summary = run_command("civil-eval", args, progress, on_end=progress.close)
    finally:
        progress.close()
    if summary is None:
        return code
    s = summary.as_json()
    source = (
        str(args.scenarios)
        if args.scenarios
        else f"{args.split} split, seeds {args.seed}..{args.seed + args.episodes - 1}"
    )
    out = args.plot or Path(f"eval-{summary.task}-{args.split}.png")
    plot(summary, out, f"{Path(args.model).name}: {source}")
    if args.json:
        print(
            json.dumps(
                {
                    k: s[k]
                    for k in (
                        "success_rate",
                        "seen_success_rate",
                        "unseen_success_rate",
                        "episodes",
                        "seen_episodes",
                        "unseen_episodes",
                        "successes",
                        "stopped_by",
                        "retried",
                        "retried_by",
                        "model_precision",
                    )
                }
                # How the runtime kept up while it ran (absent where no tick ran).
                | {k: s.get(k) for k in _TIMING}
                | {
                    "per_episode": [
                        {
                            k: e[k]
                            for k in ("seed", "seen", "success", "steps", "target_xy", "ended_by")
                        }
                        for e in summary.per_episode
                    ]
                }
            ),
            flush=True,
        )
    else:
        print(f"{'region':<10}{'episodes':>10}{'successes':>11}{'rate':>8}")
        for name, rate_key, n_key in (
            ("seen", "seen_success_rate", "seen_episodes"),
            ("unseen", "unseen_success_rate", "unseen_episodes"),
            ("all", "success_rate", "episodes"),
        ):
            n = s[n_key]
            rate = s[rate_key]
            succ = round(rate * n) if rate is not None else 0
            print(f"{name:<10}{n:>10}{succ:>11}{'-' if rate is None else f'{rate:.2f}':>8}")
        if s["retried"]:
            print(f"episodes run again: {s['retried']} ({', '.join(s['retried_by'])})")
        print(f"plot: {out}")
    return exit_status(code, summary)


if __name__ == "__main__":
    sys.exit(main())
