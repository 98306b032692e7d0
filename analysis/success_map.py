"""Where on the table a policy succeeds: success against the target's distance from the
regions the training scenarios used, from ``civil-eval --json`` results.

    python -m civil.analysis.success_map EVAL.json [EVAL.json ...] [--task pick] [--plot PATH]
                                         [--json]

Each file is one evaluation (``civil-eval --json`` output, as bench/reproduce.py keeps it
in ``<method>.eval.json``), which lists every episode with the scenario's seed and where its
target stood. Episodes are binned by the target's distance from the nearest seen region
(``SEEN_REGIONS`` in civil.sim_robot.tasks): seen (inside one), under 5 cm, 5-10 cm and
over 10 cm outside. On pick the last bin is mostly the strip between the two seen
regions (|y| < 12 cm), which no demonstration shows. Files of the same method (the name
before ``.eval.json``) are also pooled. ``--plot`` draws each evaluation's episodes on the
table, seen regions shaded: a filled circle for a success, a cross for a failure.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from civil.sim_robot.tasks import SEEN_REGIONS, TABLE, TASKS

BINS = (("seen", 0.0, 0.0), ("<5 cm", 0.0, 0.05), ("5-10 cm", 0.05, 0.10), (">10 cm", 0.10, 9.0))


class MapError(ValueError):
    pass


def label(path: Path) -> str:
    """``runs/r/pick/demos40/seed0/civil.eval.json`` → ``seed0/civil``."""
    return f"{path.parent.name}/{path.name.removesuffix('.eval.json')}"


def task_of(path: Path, default: str) -> str:
    return next((part for part in path.parts if part in TASKS), default)


def episodes(path: Path) -> list[dict]:
    """The episodes of one evaluation, each with the target's xy; MapError if the file
    does not hold them (an older evaluation, or not civil-eval's output)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapError(f"{path}: not a readable JSON file ({exc})") from None
    eps = doc.get("per_episode") if isinstance(doc, dict) else None
    if not isinstance(eps, list) or not eps:
        raise MapError(f"{path}: no per_episode list (run civil-eval --json again)")
    for e in eps:
        xy = e.get("target_xy") if isinstance(e, dict) else None
        if not (isinstance(xy, list) and len(xy) == 2 and isinstance(e.get("success"), bool)):
            raise MapError(f"{path}: an episode without target_xy and success: {e!r}")
    return eps


def bin_of(task: str, xy: list[float]) -> str:
    d = min(r.distance(xy) for r in SEEN_REGIONS[task])
    if d == 0.0:
        return "seen"
    return next(name for name, lo, hi in BINS[1:] if lo <= d < hi)


def tally(task: str, eps: list[dict]) -> dict[str, list[int]]:
    """Per bin: [successes, episodes]."""
    out = {name: [0, 0] for name, _, _ in BINS}
    for e in eps:
        cell = out[bin_of(task, e["target_xy"])]
        cell[0] += int(e["success"])
        cell[1] += 1
    return out


def table(rows: list[tuple[str, dict[str, list[int]]]]) -> str:
    head = "| evaluation | " + " | ".join(name for name, _, _ in BINS) + " | all |"
    lines = [head, "|---|" + "---:|" * (len(BINS) + 1)]
    for name, t in rows:
        total = [sum(v[0] for v in t.values()), sum(v[1] for v in t.values())]
        cells = [f"{s}/{n}" if n else "-" for s, n in (*t.values(), total)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(runs: list[tuple[str, str, list[dict]]], path: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.patches import Rectangle  # noqa: PLC0415

    cols = min(3, len(runs))
    nrows = -(-len(runs) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.4 * cols, 2.2 * nrows), squeeze=False)
    for ax in axes.flat[len(runs) :]:
        ax.axis("off")
    for ax, (name, task, eps) in zip(axes.flat, runs, strict=False):
        for r in SEEN_REGIONS[task]:
            ax.add_patch(
                Rectangle(
                    (r.y[0], r.x[0]), r.y[1] - r.y[0], r.x[1] - r.x[0], color="0.85", zorder=0
                )
            )
        ok = [e["target_xy"] for e in eps if e["success"]]
        bad = [e["target_xy"] for e in eps if not e["success"]]
        if ok:
            ax.scatter([p[1] for p in ok], [p[0] for p in ok], s=14, c="tab:green")
        if bad:
            ax.scatter([p[1] for p in bad], [p[0] for p in bad], s=18, c="tab:red", marker="x")
        ax.set_xlim(TABLE.y[1] + 0.01, TABLE.y[0] - 0.01)  # seen from the robot: +y on the left
        ax.set_ylim(TABLE.x[0] - 0.01, TABLE.x[1] + 0.01)
        ax.set_aspect("equal")
        ax.set_title(f"{name}: {len(ok)}/{len(eps)}", fontsize=8)
        ax.tick_params(labelsize=6)
    fig.supxlabel("y (m)", fontsize=8)
    fig.supylabel("x (m)", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m civil.analysis.success_map", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("evals", type=Path, nargs="+")
    p.add_argument("--task", choices=TASKS, default="pick", help="when the path does not say")
    p.add_argument("--plot", type=Path, help="PNG of each evaluation's episodes on the table")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        runs = [(label(f), task_of(f, args.task), episodes(f)) for f in args.evals]
    except MapError as exc:
        print(f"success_map: {exc}", file=sys.stderr)
        return 2
    rows = [(name, tally(task, eps)) for name, task, eps in runs]
    pooled: dict[tuple[str, str], list[list[dict]]] = {}
    for name, task, eps in runs:
        pooled.setdefault((name.split("/")[-1], task), []).append(eps)
    rows += [
        (f"{method} ({len(evals)} evaluations)", tally(task, [e for eps in evals for e in eps]))
        for (method, task), evals in pooled.items()
        if len(evals) > 1
    ]
    if args.json:
        print(json.dumps({name: t for name, t in rows}))
    else:
        print(table(rows))
    if args.plot:
        plot(runs, args.plot)
        if not args.json:
            print(f"plot: {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
