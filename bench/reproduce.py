"""Reproduction: CIVIL against BC and the ablations, on scenarios no one trained on.

    python bench/reproduce.py [--out runs/reproduce] [--tasks pick light stack]
                              [--demos 10 20 40] [--seeds 0 1 2]
                              [--methods civil bc explicit implicit] [--episodes 50]
                              [--epochs N] [--threads N]
    python bench/reproduce.py --report-only [--out runs/reproduce]
                              [--from DIR[:METHOD,...] ...] [--archive DIR]

For each task and seed it collects the largest number of demonstrations asked for (with as
many play episodes) once; the smaller sizes train on the first N demonstrations and the
first N play episodes of that file (``civil-train --demos N``), so a learning curve
compares the same demonstrations. For each (task, N, seed, method) it trains with the fast
preset, exports, and evaluates with ``civil-eval`` on the test split, seen and unseen target
regions reported apart. Every step is the project's own command line, run as a subprocess.

``--epochs`` trains every run for that many phase-1 epochs instead of the preset's
(``civil-train --epochs``, phase 2 scaled with it); the folder records the schedule (and
the preset's batching, ``chunk``, whether its small CNN has the pooled features and
whether its BatchNorm statistics are recomputed before each validation, whether the
explicit features come from the keypoints alone, and the control steps its collections
record after success, ``civil-collect``'s per-task tail) in
``recipe.json`` and refuses another one, so a
resumed folder never mixes schedules. ``--threads`` sets each training's torch threads; it
changes the speed, not the schedule, and is not recorded; nor is ``--retries``, how many
episodes stopped by a loaded machine (stale frames, missed deadlines) each evaluation runs
again instead of failing. ``--first-window-weight`` weighs
each demonstration's first window in L_policy for every method (``civil-train
--first-window-weight``) and is recorded in the recipe; so are the play frames in each
phase-1 batch for L_explicit (``--phase1-play-frames``, default the preset's; recorded
when not 0), and ``--marker-select off|blend|mixture``, the gate on the markers for
every method (``civil-train --[no-]marker-select [--[no-]select-mixture]``); left out,
each method gets its preset's: the fast preset's taught mixture for civil and explicit,
none for bc and implicit. ``--route-by-label`` (recorded) trains that mixture on the
reached marker's expert alone (``civil-train --route-by-label``).
Reproductions side by side may share a (task, seed): the collection of a seed's dataset holds a lock on it
(``seedN-data.hdf5.lock``), so the second waits and then finds the file complete.

It resumes: a step whose output exists is skipped (checkpoints, exports and results are
all written atomically), so running it again after an interruption goes on where it
stopped, and a training cut short goes on from its last finished epoch (``civil-train
--resume``). It prints one line per step, and at the end (or with ``--report-only``, from
whatever runs have finished) a table of mean and spread over seeds, ``summary.json``,
``table.md`` and ``figure.png`` under ``--out``, whether the targets hold
(``targets``: printed after the table, in ``table.md`` and ``targets.json``), and one line
per cell: its successes and, from its training record, the kept epoch, its validation
numbers and the training's wall time (``cells_table``).
``--report-only --from`` reports over several folders instead (each with the methods after
its colon, or all of them), for cells trained under different recipes (BC in one folder,
CIVIL with the gate in another); a cell (task, demonstrations, seed, method) found in two
of them is refused.

Beside each finished training it writes ``<method>.train.json``: for each phase the epoch
kept and its validation numbers, and the training's wall time. ``--archive DIR`` copies
the recipe and every finished cell's results and training records (a few kilobytes a
cell) to DIR in the same layout, so that a report over them (``--report-only --from DIR``)
outlives the data, checkpoints and exports, which are too large to keep with the code.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from civil.sim_robot.collect import SUCCESS_TAIL
from civil.trainer.checkpoint import CheckpointError, load_checkpoint
from civil.trainer.config import MethodSwitches, TrainConfig
from civil.trainer.state import StateError, load_state, state_path

METHODS = ("civil", "bc", "explicit", "implicit")
TASKS = ("pick", "light", "stack")
RATES = ("success_rate", "seen_success_rate", "unseen_success_rate")
# The targets (``targets``): pick at 40 demonstrations, CIVIL's success on unseen
# regions and its lead over BC there; every cell over this many seeds.
PICK_UNSEEN = 0.8
PICK_MARGIN = 0.3
SEEDS_ASKED = 3
EVAL_SEED = 500_000  # test scenarios: the same for every method, never a collection seed
DATA_SEED_STRIDE = 10_000  # collection seeds of one reproduction seed


@dataclass(frozen=True)
class Run:
    task: str
    demos: int
    seed: int
    method: str

    def folder(self, out: Path) -> Path:
        return out / self.task / f"demos{self.demos}" / f"seed{self.seed}"

    def label(self) -> str:
        return f"{self.task} N={self.demos} seed={self.seed} {self.method}"


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


class Steps:
    """Runs each step as a subprocess unless its output exists; logs one line per step."""

    def __init__(self, out: Path, dry_run: bool) -> None:
        self.out = out
        self.dry_run = dry_run
        self.t0 = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)
        self.log = out / "reproduce.log"

    def say(self, text: str) -> None:
        line = f"[{time.perf_counter() - self.t0:7.0f} s] {text}"
        print(line, flush=True)
        with self.log.open("a") as f:
            f.write(line + "\n")

    def run(self, what: str, output: Path | None, argv: list[str]) -> bool:
        """Run ``argv`` to make ``output`` (None: always run); False when it failed (the
        reason is logged)."""
        if output is not None and output.exists():
            self.say(f"{what}: done before ({output})")
            return True
        if self.dry_run:
            self.say(f"{what}: would run {' '.join(argv)}")
            return False
        self.say(f"{what}: {' '.join(argv)}")
        tool = _tool(argv[0])
        if tool is None:
            self.say(f"{what}: FAILED: {argv[0]} is not installed beside {sys.executable}")
            return False
        t = time.perf_counter()
        proc = subprocess.run([tool, *argv[1:]], check=False, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["(no output)"]
            self.say(f"{what}: FAILED (exit {proc.returncode}): {tail[0]}")
            return False
        self.say(f"{what}: ok in {time.perf_counter() - t:.0f} s")
        if output is not None and output.suffix == ".json":
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
            if not lines:
                self.say(f"{what}: FAILED: no JSON line in the output")
                return False
            _atomic_write(output, lines[-1] + "\n")
        return True


def _interrupted(state: Path) -> str:
    """How far the interrupted training whose state is ``state`` got."""
    try:
        s = load_state(state)
    except StateError as exc:
        return f"its state cannot be continued ({exc})"
    total = s.config.epochs if s.phase == 1 else s.config.phase2_epochs
    return (
        f"interrupted after epoch {s.epoch + 1} of {total} of phase {s.phase} "
        f"({s.seconds:.0f} s); goes on from there"
    )


def _tool(name: str) -> str | None:
    """The command ``name`` of the environment running this script (its ``bin`` folder, so
    an unactivated ``.venv/bin/python bench/reproduce.py`` finds its tools), else on PATH."""
    here = Path(sys.executable).parent / name
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    return shutil.which(name)


@contextlib.contextmanager
def _locked(path: Path):
    """Hold an exclusive lock on ``path`` (created if missing) for the ``with`` block."""
    with path.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def dataset(steps: Steps, task: str, seed: int, demos: int, ready: set) -> Path | None:
    """The dataset of one task and seed, collected (or completed) once per invocation.

    ``civil-collect --append`` records only the episodes a file still lacks and finishes it,
    so it also completes a file an interrupted collection left behind. The collection holds
    a lock beside the file: another reproduction reaching the same seed waits for it.
    """
    path = steps.out / task / f"seed{seed}-data.hdf5"
    if (task, seed) in ready:
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    argv = [
        "civil-collect",
        "--task",
        task,
        "--episodes",
        str(demos),
        "--play",
        str(demos),
        "--seed",
        str(seed * DATA_SEED_STRIDE),
        "--out",
        str(path),
        "--append",
        "--no-progress",
    ]
    with _locked(path.with_name(path.name + ".lock")):
        ok = steps.run(f"collect {task} seed={seed} ({demos} demos + {demos} play)", None, argv)
    if not ok:
        return None
    ready.add((task, seed))
    return path


def check_recipe(out: Path, recipe: dict) -> str | None:
    """Record the training schedule of a folder, or say why it differs from the recorded one."""
    path = out / "recipe.json"
    if path.exists():
        recorded = json.loads(path.read_text())
        if recorded.get("epochs", 0) is None:  # recorded as "the preset's" when that was 50
            recorded["epochs"] = 50
        if recorded != recipe:
            return f"{out} was trained with {recorded}, not {recipe}: use another --out"
        return None
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, json.dumps(recipe) + "\n")
    return None


# civil-train's options for reproduce's --marker-select
SELECT_OPTIONS = {
    None: (),  # the preset's
    "off": ("--no-marker-select",),
    "blend": ("--marker-select", "--no-select-mixture"),
    "mixture": ("--marker-select", "--select-mixture"),
}


def _number(x: float | None) -> float | None:
    return None if x is None or math.isnan(x) else x


def training_record(ckpt: Path) -> dict:
    """What a cell's training kept, from its checkpoint: for each phase the epoch kept (the
    lowest ``val_select``, as the trainer keeps it) with its validation numbers, and the
    wall time of the whole training (resumed trainings included)."""
    ck = load_checkpoint(ckpt)
    h = ck.history
    phases = []
    for phase in sorted(set(h.get("phase", []))):
        rows = [i for i, p in enumerate(h["phase"]) if p == phase]
        kept = min(rows, key=lambda i: (math.isnan(h["val_select"][i]), h["val_select"][i]))
        phases.append(
            {
                "phase": phase,
                "epochs": len(rows),
                "kept_epoch": h["epoch"][kept],
                **{
                    k: _number(h[k][kept])
                    for k in (
                        "val_action_mse",
                        "val_policy_first",
                        "val_causal",
                        "val_gate_accuracy",
                    )
                    if k in h
                },
            }
        )
    seconds = h.get("seconds") or [float("nan")]
    return {
        "method": ck.config.method,
        "sha256": ck.sha256,
        "seconds": _number(seconds[-1]),
        "phases": phases,
    }


def record_training(steps: Steps, ckpt: Path, record: Path) -> bool:
    """``record`` (``training_record`` as JSON) beside a finished training, once."""
    if record.exists() or steps.dry_run:
        return True
    try:
        doc = training_record(ckpt)
    except CheckpointError as exc:
        steps.say(f"record {ckpt}: FAILED: {exc}")
        return False
    _atomic_write(record, json.dumps(doc) + "\n")
    return True


# A cell's files that ``--archive`` keeps: small, and all the report needs.
RECORDS = ("*.eval.json", "*.train.json")


def archive(out: Path, dest: Path) -> int:
    """Copy ``out``'s recipe and every finished cell's records (``RECORDS``) to ``dest``, in
    the same layout, so ``--report-only --from dest`` reports them without the checkpoints
    and data. Returns the number of files copied."""
    paths = [out / "recipe.json"] if (out / "recipe.json").exists() else []
    for pattern in RECORDS:
        paths += sorted(out.glob(f"*/demos*/seed*/{pattern}"))
    for path in paths:
        target = dest / path.relative_to(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)
    return len(paths)


def one_run(
    steps: Steps,
    run: Run,
    data: Path,
    episodes: int,
    epochs: int | None = None,
    threads: int | None = None,
    first_window_weight: float | None = None,
    retries: int = 0,
    phase1_play_frames: int | None = None,
    marker_select: str | None = None,
    select_target_weight: float | None = None,
    route_by_label: bool = False,
) -> Path | None:
    folder = run.folder(steps.out)
    folder.mkdir(parents=True, exist_ok=True)
    ckpt, model, result = (
        folder / f"{run.method}.pt",
        folder / run.method,
        folder / f"{run.method}.eval.json",
    )
    if not ckpt.exists() and state_path(ckpt).exists():
        steps.say(f"train {run.label()}: {_interrupted(state_path(ckpt))}")
    trains_markers = MethodSwitches.of(run.method).marker_loss
    ok = steps.run(
        f"train {run.label()}",
        ckpt,
        [
            "civil-train",
            str(data),
            "--method",
            run.method,
            "--preset",
            "fast",
            "--demos",
            str(run.demos),
            "--seed",
            str(run.seed),
            "--out",
            str(ckpt),
            "--no-progress",
            "--resume",  # an interrupted training goes on from its last epoch
            *([] if epochs is None else ["--epochs", str(epochs)]),
            *([] if threads is None else ["--threads", str(threads)]),
            *(
                []
                if first_window_weight is None
                else ["--first-window-weight", str(first_window_weight)]
            ),
            *(
                []
                if phase1_play_frames is None
                else ["--phase1-play-frames", str(phase1_play_frames)]
            ),
            *SELECT_OPTIONS[marker_select],
            *(
                ["--select-target-weight", str(select_target_weight)]
                if select_target_weight is not None and trains_markers
                else []
            ),
            *(["--route-by-label"] if route_by_label and trains_markers else []),
        ],
    )
    ok = ok and record_training(steps, ckpt, folder / f"{run.method}.train.json")
    ok = ok and steps.run(
        f"export {run.label()}", model, ["civil-export", str(ckpt), "--out", str(model)]
    )
    ok = ok and steps.run(
        f"eval {run.label()}",
        result,
        [
            "civil-eval",
            "--model",
            str(model),
            "--task",
            run.task,
            "--split",
            "test",
            "--episodes",
            str(episodes),
            "--seed",
            str(EVAL_SEED),
            "--plot",
            str(folder / f"{run.method}.eval.png"),
            "--retries",
            str(retries),
            "--json",
        ],
    )
    return result if ok else None


# ---------------------------------------------------------------- the report


def _mean_std(values: list[float]) -> tuple[float, float]:
    if not values:
        return math.nan, math.nan
    m = sum(values) / len(values)
    if len(values) < 2:
        return m, math.nan
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / (len(values) - 1))


def parse_source(text: str) -> tuple[Path, tuple[str, ...]]:
    """``DIR`` or ``DIR:METHOD[,METHOD...]`` -> the folder and the methods taken from it."""
    folder, _, names = text.partition(":")
    methods = tuple(m for m in names.split(",") if m) if names else METHODS
    unknown = sorted(set(methods) - set(METHODS))
    if not folder or unknown:
        raise ValueError(
            f"--from {text!r}: expected DIR or DIR:METHOD[,METHOD...] with methods from "
            f"{', '.join(METHODS)}" + (f" (not {', '.join(unknown)})" if unknown else "")
        )
    if not Path(folder).is_dir():
        raise ValueError(f"--from {text!r}: no folder {folder}")
    return Path(folder), methods


def collect_sources(sources: list[tuple[Path, tuple[str, ...]]]) -> list[dict]:
    """``collect_results`` over several folders, each with its methods; one cell each."""
    rows: list[dict] = []
    where: dict[tuple, Path] = {}
    for folder, methods in sources:
        for r in collect_results(folder):
            if r["method"] not in methods:
                continue
            cell = (r["task"], r["demos"], r["seed"], r["method"])
            if cell in where:
                raise ValueError(
                    f"{r['task']} N={r['demos']} seed={r['seed']} {r['method']} is in both "
                    f"{where[cell]} and {folder}: say which with DIR:METHODS"
                )
            where[cell] = folder
            rows.append(r)
    return rows


def collect_results(out: Path) -> list[dict]:
    rows = []
    for path in sorted(out.glob("*/demos*/seed*/*.eval.json")):
        seed_dir, demos_dir, task_dir = path.parent, path.parent.parent, path.parent.parent.parent
        doc = json.loads(path.read_text())
        rows.append(
            {
                "task": task_dir.name,
                "demos": int(demos_dir.name.removeprefix("demos")),
                "seed": int(seed_dir.name.removeprefix("seed")),
                "method": path.name.removesuffix(".eval.json"),
                **{k: doc.get(k) for k in (*RATES, "episodes", "seen_episodes", "unseen_episodes")},
                "training": _training(path.with_name(path.name.replace(".eval.", ".train."))),
            }
        )
    return rows


def _training(record: Path) -> dict | None:
    """The model a cell evaluated, from its training record: the last phase's kept epoch
    (the weights exported) with its validation numbers, and the wall time."""
    if not record.exists():
        return None
    doc = json.loads(record.read_text())
    last = doc["phases"][-1] if doc.get("phases") else {}
    return {**last, "seconds": doc.get("seconds")}


def summarise(rows: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["demos"], r["method"]), []).append(r)
    out = []
    for (task, demos, method), rs in sorted(
        groups.items(), key=lambda kv: (TASKS.index(kv[0][0]), kv[0][1], METHODS.index(kv[0][2]))
    ):
        entry = {"task": task, "demos": demos, "method": method, "seeds": len(rs)}
        for k in RATES:
            vals = [r[k] for r in rs if r[k] is not None]
            entry[k], entry[k.replace("rate", "std")] = _mean_std(vals)
        entry["episodes_per_seed"] = rs[0]["episodes"]
        out.append(entry)
    return out


def _fmt(m: float, s: float) -> str:
    if math.isnan(m):
        return "-"
    return f"{m:.2f}" if math.isnan(s) else f"{m:.2f} ± {s:.2f}"


def table(summary: list[dict]) -> str:
    lines = [
        "| task | demos | method | seeds | all | seen | unseen |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for e in summary:
        cells = [_fmt(e[k], e[k.replace("rate", "std")]) for k in RATES]
        lines.append(
            f"| {e['task']} | {e['demos']} | {e['method']} | {e['seeds']} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines)


def _count(rate: float | None, n: int | None) -> str:
    return "-" if rate is None or not n else f"{round(rate * n)}/{n}"


def cells_table(rows: list[dict]) -> str:
    """One line per cell (task, demonstrations, seed, method): its successes, and the
    training behind it where the cell has a training record."""
    lines = [
        "| task | demos | seed | method | all | seen | unseen "
        "| kept epoch: val action MSE / first windows | gate right (val) | training wall |",
        "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    order = sorted(
        rows,
        key=lambda r: (TASKS.index(r["task"]), r["demos"], METHODS.index(r["method"]), r["seed"]),
    )
    for r in order:
        t = r.get("training") or {}
        mse, first, gate, wall = (
            t.get(k) for k in ("val_action_mse", "val_policy_first", "val_gate_accuracy", "seconds")
        )
        kept = (
            "-"
            if t.get("kept_epoch") is None
            else f"{t['kept_epoch']}: "
            + " / ".join("-" if v is None else f"{v:.3f}" for v in (mse, first))
        )
        lines.append(
            f"| {r['task']} | {r['demos']} | {r['seed']} | {r['method']} "
            f"| {_count(r['success_rate'], r['episodes'])} "
            f"| {_count(r['seen_success_rate'], r['seen_episodes'])} "
            f"| {_count(r['unseen_success_rate'], r['unseen_episodes'])} | {kept} "
            f"| {'-' if gate is None else f'{gate:.3f}'} "
            f"| {'-' if wall is None else f'{wall:.0f} s'} |"
        )
    return "\n".join(lines)


def targets(summary: list[dict]) -> list[dict]:
    """The issue's targets, each with its value and whether it holds.

    On pick with 40 demonstrations: CIVIL at ``PICK_UNSEEN`` or more on unseen regions,
    and ``PICK_MARGIN`` or more above BC there. On light and stack, at 40 demonstrations and
    every other size reported: CIVIL's success ahead of BC's by more than the spread over
    seeds, taken as the sum of the two methods' standard deviations (the stricter reading).
    A target whose cells are missing is listed with ``holds`` None, as is the spread where
    either method has fewer than 2 seeds; ``seeds`` is the fewer of the two methods' (the
    issue asks for ``SEEDS_ASKED``). Values not known are None."""
    by = {(e["task"], e["demos"], e["method"]): e for e in summary}
    cells = {(e["task"], e["demos"]) for e in summary} | {(t, 40) for t in TASKS}
    out = []
    for task, demos in sorted(cells, key=lambda c: (TASKS.index(c[0]), c[1])):
        civil, bc = by.get((task, demos, "civil")), by.get((task, demos, "bc"))
        both = civil is not None and bc is not None
        unseen = "unseen_success_rate"
        if task == "pick" and demos == 40:
            goals = [
                (
                    f"CIVIL unseen >= {PICK_UNSEEN:.2f}",
                    civil[unseen] if civil else math.nan,
                    PICK_UNSEEN,
                    False,
                ),
                (
                    f"CIVIL - BC unseen >= {PICK_MARGIN:.2f}",
                    civil[unseen] - bc[unseen] if both else math.nan,
                    PICK_MARGIN,
                    False,
                ),
            ]
        elif task in ("light", "stack"):
            goals = [
                (
                    "CIVIL - BC > spread over seeds",
                    civil["success_rate"] - bc["success_rate"] if both else math.nan,
                    civil["success_std"] + bc["success_std"] if both else math.nan,
                    True,
                )
            ]
        else:
            goals = []
        for target, value, threshold, strict in goals:  # strict: above, not at least
            known = not (math.isnan(value) or math.isnan(threshold))
            out.append(
                {
                    "task": task,
                    "demos": demos,
                    "target": target,
                    "value": value if not math.isnan(value) else None,
                    "threshold": threshold if not math.isnan(threshold) else None,
                    "holds": (value > threshold if strict else value >= threshold)
                    if known
                    else None,
                    "seeds": min(civil["seeds"] if civil else 0, bc["seeds"] if bc else 0),
                }
            )
    return out


def targets_table(rows: list[dict]) -> str:
    lines = [
        f"| task | demos | target | value | threshold | holds | seeds (of {SEEDS_ASKED}) |",
        "| --- | ---: | --- | ---: | ---: | --- | ---: |",
    ]
    for r in rows:
        holds = {True: "yes", False: "no", None: "-"}[r["holds"]]
        value, threshold = ("-" if x is None else f"{x:.2f}" for x in (r["value"], r["threshold"]))
        lines.append(
            f"| {r['task']} | {r['demos']} | {r['target']} | {value} | {threshold} | {holds} "
            f"| {r['seeds']} |"
        )
    return "\n".join(lines)


def spread_bars(means: list[float], stds: list[float]) -> list[list[float]]:
    """Error bars (below, above) of rates: one standard deviation each way, cut at 0 and 1
    (a rate's bar past 1.0 would draw a success no seed can have); none without a spread."""
    below, above = [], []
    for m, sd in zip(means, stds, strict=True):
        spread = 0.0 if math.isnan(sd) else sd
        below.append(min(spread, m))
        above.append(min(spread, 1.0 - m))
    return [below, above]


def figure(summary: list[dict], path: Path) -> None:
    """Success on unseen (filled circles, solid) and seen (open squares, dashed) target
    regions against the number of demonstrations, one panel per task, one colour per
    method (nudged apart along x so that equal values stay visible), bars = spread over
    seeds (``spread_bars``); one legend for all panels."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    tasks = [t for t in TASKS if any(e["task"] == t for e in summary)]
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(4.2 * max(1, len(tasks)), 3.6))
    axes = [axes] if len(tasks) <= 1 else list(axes)
    colours = dict(zip(METHODS, ("tab:orange", "tab:blue", "tab:green", "tab:purple"), strict=True))
    styles = (("unseen_success_rate", "-o", None), ("seen_success_rate", "--s", "none"))
    legend: dict[str, object] = {}
    counts = sorted({e["demos"] for e in summary})
    for ax, task in zip(axes, tasks, strict=False):
        for i, method in enumerate(METHODS):
            es = sorted(
                (e for e in summary if e["task"] == task and e["method"] == method),
                key=lambda e: e["demos"],
            )
            if not es:
                continue
            n = [e["demos"] + 0.6 * (i - (len(METHODS) - 1) / 2) for e in es]
            for key, fmt, face in styles:
                std = key.replace("rate", "std")
                means = [e[key] for e in es]
                handle = ax.errorbar(
                    n,
                    means,
                    yerr=spread_bars(means, [e[std] for e in es]),
                    fmt=fmt,
                    color=colours[method],
                    markerfacecolor=face,
                    capsize=3,
                )
                legend.setdefault(f"{method} ({key.split('_')[0]})", handle)
        ax.set_title(task)
        ax.set_xticks(counts)
        ax.set_xlim(min(counts) - 5, max(counts) + 5)
        ax.set_xlabel("demonstrations")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate (test split)")
    axes[-1].legend(
        legend.values(), legend.keys(), fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5)
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(out: Path, rows: list[dict] | None = None) -> list[dict]:
    """The tables (over seeds, the targets, each cell), summary.json and figure.png under
    ``out``, of its own results or of ``rows`` (``collect_sources``)."""
    rows = collect_results(out) if rows is None else rows
    summary = summarise(rows)
    out.mkdir(parents=True, exist_ok=True)
    goals = targets(summary)  # never empty: pick, light and stack at 40 are always listed
    text = table(summary) + "\n\n" + targets_table(goals)
    if rows:
        text += "\n\n" + cells_table(rows)
    _atomic_write(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    _atomic_write(out / "targets.json", json.dumps(goals, indent=1) + "\n")
    _atomic_write(out / "table.md", text + "\n")
    if summary:
        figure(summary, out / "figure.png")
    print(text)
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    p.add_argument("--demos", nargs="+", type=int, default=[10, 20, 40])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--episodes", type=int, default=50, help="test episodes per evaluation")
    p.add_argument("--epochs", type=int, help="phase-1 epochs of every run (default: the preset's)")
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads of each training (default: torch's choice; 1 when two reproductions"
        " share a 2-core machine, where two trainings of 2 threads each lose much to contention)",
    )
    p.add_argument(
        "--first-window-weight",
        type=float,
        help="weight in L_policy of each demonstration's first window, for every method "
        "(civil-train --first-window-weight; recorded in the recipe)",
    )
    p.add_argument(
        "--phase1-play-frames",
        type=int,
        help="play frames in each phase-1 batch for L_explicit alone, for every method "
        "that trains markers (civil-train --phase1-play-frames; recorded in the recipe)",
    )
    p.add_argument(
        "--marker-select",
        choices=("off", "blend", "mixture"),
        help="every method's explicit token holds one marker chosen by a gate on the implicit "
        "features (civil-train --marker-select; mixture: and --select-mixture), or none "
        "(off); one network for all methods (recorded in the recipe). Default: each "
        "method's preset's (fast: the taught mixture for civil and explicit, none for bc "
        "and implicit)",
    )
    p.add_argument(
        "--select-target-weight",
        type=float,
        help="the weight of the gate's cross-entropy against the marker each demonstration "
        "reached, for the methods that train markers (civil, explicit; default the preset's; "
        "civil-train --select-target-weight; recorded in the recipe)",
    )
    p.add_argument(
        "--route-by-label",
        action="store_true",
        help="train the gate's mixture on each window's reached marker's expert alone, for the "
        "methods that train markers (civil-train --route-by-label; recorded in the recipe)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=3,
        help="episodes of an evaluation stopped by stale frames or missed deadlines (a loaded"
        " machine) that civil-eval runs again (civil-eval --retries; default 3)",
    )
    p.add_argument("--report-only", action="store_true", help="summarise finished runs only")
    p.add_argument(
        "--from",
        dest="sources",
        nargs="+",
        metavar="DIR[:METHOD,...]",
        help="with --report-only: report over these folders' results (each with the methods "
        "named, or all) into --out, instead of --out's own",
    )
    p.add_argument(
        "--archive",
        type=Path,
        metavar="DIR",
        help="at the end, copy --out's recipe and each finished cell's results and training "
        "record (the kept epochs' validation numbers, the wall time) to DIR in the same "
        "layout: a few kilobytes a cell, enough for --report-only --from DIR",
    )
    p.add_argument("--dry-run", action="store_true", help="print the steps left to run")
    args = p.parse_args(argv)
    if min(args.demos) < 2 or args.episodes < 1:
        p.error("--demos must be >= 2 (one episode is held out) and --episodes >= 1")
    if args.epochs is not None and args.epochs < 1:
        p.error("--epochs must be >= 1")
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be >= 1")
    if args.retries < 0:
        p.error("--retries must be >= 0")
    if args.select_target_weight is not None and (
        args.marker_select == "off" or not args.select_target_weight >= 0
    ):
        p.error(
            "--select-target-weight must be >= 0 and teaches a gate: not with --marker-select off"
        )
    if args.route_by_label and args.marker_select in ("off", "blend"):
        p.error("--route-by-label routes the gate's mixture: not with --marker-select off or blend")
    given = {
        k: getattr(args, k)
        for k in ("first_window_weight", "phase1_play_frames")
        if getattr(args, k) is not None
    }
    try:  # the trainer's own checks, before any collection
        preset_cfg = TrainConfig(**given)  # the fast preset, with what was given
    except ValueError as exc:
        p.error(str(exc))
    rows = None
    if args.sources:
        if not args.report_only:
            p.error("--from reports over other folders: only with --report-only")
        try:
            rows = collect_sources([parse_source(t) for t in args.sources])
        except ValueError as exc:
            p.error(str(exc))
    if not args.report_only:
        # the phase-1 epochs the runs train for: --epochs, or the preset's
        epochs = preset_cfg.epochs if args.epochs is None else args.epochs
        recipe = {"epochs": epochs, "chunk": preset_cfg.chunk}
        if args.first_window_weight is not None:  # older folders' recipes lack it
            recipe["first_window_weight"] = args.first_window_weight
        if args.marker_select is not None:
            recipe["marker_select"] = args.marker_select
        if args.select_target_weight is not None:
            recipe["select_target_weight"] = args.select_target_weight
        if args.route_by_label:
            recipe["route_by_label"] = True
        if preset_cfg.phase1_play_frames:  # folders trained before phase 1 saw play lack it
            recipe["phase1_play_frames"] = preset_cfg.phase1_play_frames
        if preset_cfg.model.pooled:  # folders trained before the pooled features lack it
            recipe["pooled"] = True
        if preset_cfg.precise_norm:  # and before precise BatchNorm
            recipe["precise_norm"] = True
        if preset_cfg.model.explicit_from_keypoints:  # and before the explicit head of its own
            recipe["explicit_from_keypoints"] = True
        tails = {task: n for task, n in SUCCESS_TAIL.items() if n}
        if tails:  # and data collected before stack's demonstrations kept the release
            recipe["success_tail"] = tails
        problem = check_recipe(args.out, recipe)
        if problem:
            p.error(problem)
        steps = Steps(args.out, args.dry_run)
        runs = [
            Run(task, n, seed, method)
            for task in args.tasks
            for seed in args.seeds
            for n in sorted(args.demos, reverse=True)
            for method in args.methods
        ]
        failed = 0
        ready: set = set()
        for i, run in enumerate(runs, 1):
            print(f"--- run {i}/{len(runs)}: {run.label()}", flush=True)
            data = dataset(steps, run.task, run.seed, max(args.demos), ready)
            if data is None:
                failed += 1
                continue
            failed += (
                one_run(
                    steps,
                    run,
                    data,
                    args.episodes,
                    args.epochs,
                    args.threads,
                    args.first_window_weight,
                    args.retries,
                    args.phase1_play_frames,
                    args.marker_select,
                    args.select_target_weight,
                    args.route_by_label,
                )
                is None
            )
        if failed:
            print(
                f"reproduce: {failed} of {len(runs)} runs did not finish (see {steps.log})",
                file=sys.stderr,
            )
    report(args.out, rows)
    if args.archive:
        print(f"archived {archive(args.out, args.archive)} files to {args.archive}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
