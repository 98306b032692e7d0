"""Reproduction: CIVIL against BC and the ablations, on scenarios no one trained on.

    python bench/reproduce.py [--preset fast|paper] [--out runs/reproduce]
                              [--tasks pick light stack] [--demos 10 20 40] [--seeds 0 1 2]
                              [--methods civil bc explicit implicit] [--episodes 50]
                              [--threads N] [--retries N] [--archive DIR] [--dry-run]
    python bench/reproduce.py --report-only [--out runs/reproduce]
                              [--from DIR[:METHOD,...] ...] [--archive DIR] [--results FILE]

For each task and seed it collects the largest number of demonstrations asked for (with as
many play episodes) once; the smaller sizes train on the first N demonstrations and the
first N play episodes of that file (``civil-train --demos N``), so a learning curve
compares the same demonstrations. For each (task, N, seed, method) it trains the named
recipe (``civil-train --preset NAME``, nothing else about the recipe on the command line),
exports (``civil-export``), and evaluates with ``civil-eval`` on the test split, seen and
unseen target regions reported apart. Every step is the project's own command line, run as
a subprocess. ``--threads`` (each training's torch threads) and ``--retries`` (episodes
stopped by a loaded machine that each evaluation runs again) change how it runs, not what
it trains.

``recipe.json`` in ``--out`` records the preset's name, its config for each method the
folder trains (``civil.trainer.config.preset(NAME, METHOD).to_dict()``), the commit the
folder was started at and the control steps its collections record after success
(``civil-collect``'s per-task tail). A folder whose recorded config differs from today's
preset is refused, naming the first field that differs, so a folder never mixes recipes.
Reproductions side by side may share a (task, seed): the collection of a seed's dataset
holds a lock on it (``seedN-data.hdf5.lock``), so the second waits and then finds the file
complete.

It resumes: a step whose output exists is skipped (checkpoints, exports and results are
all written atomically), so running it again after an interruption goes on where it
stopped, and a training cut short goes on from its last finished epoch (``civil-train
--resume``). It prints how many steps are left, then one line per step; ``--dry-run``
prints the steps without running them.

Beside each finished training it writes ``<method>.train.json``: the commit, the preset
and the device (the checkpoint's ``trained_on``) it was trained with, for each phase the
epoch kept, its validation numbers and its wall time, and the training's whole wall time.

At the end (or with ``--report-only``, from whatever runs have finished) it writes a table
of mean and spread over seeds, ``summary.json``, ``table.md`` and ``figure.png`` under
``--out``, whether the targets hold (``targets``: printed after the table, in ``table.md``
and ``targets.json``), and one line per cell: its successes and, from its training record,
the kept epoch, its validation numbers and the wall time of each phase (``cells_table``).
``--report-only --from`` reports over several folders instead (each with the methods after
its colon, or all of them); a cell (task, demonstrations, seed, method) found in two of them
is refused.

``--archive DIR`` copies the recipe and, for each finished cell, its evaluation (with every
episode's outcome) and training record, and for the cells of 40 demonstrations of civil
and bc the exported ONNX model (``civil-export``'s folder, a few MB), to DIR in the same
layout: one line per cell. With a run it archives each cell as it finishes (or is found
finished), so a lost machine loses no result; with ``--report-only``, every finished cell
of ``--out``. A report over an archive (``--report-only --from DIR``) outlives the data
and checkpoints, which are too large to keep with the code.

``--results FILE`` (with ``--report-only``) writes the report into FILE between its lines
``<!-- reproduction: begin ... -->`` and ``<!-- reproduction: end -->``: docs/RESULTS.md's
reproduction section is ``python bench/reproduce.py --report-only --out docs/cells/fast
--results docs/RESULTS.md``, the archive's own report.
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
from typing import Any

from civil.sim_robot.collect import SUCCESS_TAIL
from civil.trainer.checkpoint import CheckpointError, load_checkpoint
from civil.trainer.config import PRESETS, RetiredSettingError, TrainConfig, preset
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
# The cells whose exported model ``--archive`` keeps (a few MB each): the published grid's.
ARCHIVED_MODELS = {"demos": 40, "methods": ("civil", "bc")}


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

    @classmethod
    def of_result(cls, path: Path) -> Run:
        """The cell of an evaluation ``TASK/demosN/seedS/METHOD.eval.json``."""
        seed_dir, demos_dir, task_dir = path.parent, path.parent.parent, path.parent.parent.parent
        return cls(
            task_dir.name,
            int(demos_dir.name.removeprefix("demos")),
            int(seed_dir.name.removeprefix("seed")),
            path.name.removesuffix(".eval.json"),
        )


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def source_commit() -> str:
    """``git rev-parse HEAD`` of the repository this script lives in ("unknown" without)."""
    try:
        proc = subprocess.run(
            ["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"],
            check=False,
            capture_output=True,
            text=True,
        )
    except OSError:
        return "unknown"
    return proc.stdout.strip() if proc.returncode == 0 and proc.stdout.strip() else "unknown"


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


def _data_path(out: Path, task: str, seed: int) -> Path:
    return out / task / f"seed{seed}-data.hdf5"


def dataset(steps: Steps, task: str, seed: int, demos: int, ready: set) -> Path | None:
    """The dataset of one task and seed, collected (or completed) once per invocation.

    ``civil-collect --append`` records only the episodes a file still lacks and finishes it,
    so it also completes a file an interrupted collection left behind. The collection holds
    a lock beside the file: another reproduction reaching the same seed waits for it.
    """
    path = _data_path(steps.out, task, seed)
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


# ---------------------------------------------------------------- the recipe of a folder


def recipe_of(name: str, methods: list[str] | tuple[str, ...], commit: str) -> dict[str, Any]:
    """What ``recipe.json`` records for a folder that trains ``methods`` with preset ``name``."""
    return {
        "preset": name,
        # through JSON, as read back from the file (tuples become lists)
        "configs": {
            m: json.loads(json.dumps(preset(name, m).to_dict())) for m in METHODS if m in methods
        },
        "commit": commit,
        "success_tail": {task: n for task, n in SUCCESS_TAIL.items() if n},
    }


def _first_difference(recorded: dict, now: dict, prefix: str = "train.") -> str | None:
    """The first field (``train.FIELD`` or ``model.FIELD``) where two configs differ."""
    for key in [*now, *(k for k in recorded if k not in now)]:
        old, new = recorded.get(key), now.get(key)
        if key == "model" and isinstance(old, dict) and isinstance(new, dict):
            found = _first_difference(old, new, "model.")
            if found:
                return found
        elif key not in recorded or key not in now or old != new:
            then = repr(old) if key in recorded else "absent"
            return f"{prefix}{key}: {then} then, {repr(new) if key in now else 'absent'} now"
    return None


def _config_difference(recorded: dict, now: dict) -> str | None:
    """Where a recorded config differs from ``now``, read as this version reads it: a
    setting since retired, at the value this version keeps, is no difference."""
    try:
        then = json.loads(json.dumps(TrainConfig.from_dict(recorded).to_dict()))
    except RetiredSettingError as exc:
        return str(exc)
    except (KeyError, TypeError, ValueError):
        then = recorded  # the first difference says what it lacks
    return _first_difference(then, now)


def check_recipe(out: Path, recipe: dict[str, Any]) -> str | None:
    """Record a folder's recipe (``recipe_of``), or say in one line why the recorded one is
    not today's. The commit may differ; a method the folder has not trained yet is added."""
    path = out / "recipe.json"
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, json.dumps(recipe) + "\n")
        return None
    recorded = json.loads(path.read_text())
    refuse = f"{out}: use another --out; this folder was trained "
    if "preset" not in recorded or "configs" not in recorded:
        return refuse + "by an earlier version of bench/reproduce.py (no preset recorded)"
    if recorded["preset"] != recipe["preset"]:
        return refuse + f"with the {recorded['preset']} preset, not {recipe['preset']}"
    for method, config in recipe["configs"].items():
        if method in recorded["configs"]:
            diff = _config_difference(recorded["configs"][method], config)
            if diff:
                return refuse + f"with another {recipe['preset']} preset for {method} ({diff})"
    if recorded.get("success_tail") != recipe["success_tail"]:
        return refuse + (
            f"on collections with another success tail ({recorded.get('success_tail')} then, "
            f"{recipe['success_tail']} now)"
        )
    added = {m: c for m, c in recipe["configs"].items() if m not in recorded["configs"]}
    if added:
        recorded["configs"] = {
            m: (recorded["configs"] | added)[m]
            for m in METHODS
            if m in recorded["configs"] or m in added
        }
        _atomic_write(path, json.dumps(recorded) + "\n")
    return None


# ---------------------------------------------------------------- a cell


def _number(x: float | None) -> float | None:
    return None if x is None or math.isnan(x) else x


def training_record(ckpt: Path, commit: str) -> dict[str, Any]:
    """What a cell's training kept, from its checkpoint: the commit, preset and device it
    was trained with; for each phase the epoch kept (its lowest finite ``val_select``, as
    the trainer keeps it; the phase's last epoch where none is finite) with its validation
    numbers, and the phase's wall time; and the whole training's wall time (resumed
    trainings included: the history's ``seconds`` run on across a resume)."""
    ck = load_checkpoint(ckpt)
    h = ck.history
    seconds = h.get("seconds") or []
    phases = []
    ended = 0.0  # the wall time at the end of the phase before
    for phase in sorted(set(h.get("phase", []))):
        rows = [i for i, p in enumerate(h["phase"]) if p == phase]
        finite = [i for i in rows if math.isfinite(h["val_select"][i])]
        kept = min(finite, key=lambda i: h["val_select"][i], default=rows[-1])
        end = seconds[rows[-1]] if seconds else math.nan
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
                "seconds": _number(end - ended),
            }
        )
        ended = end
    return {
        "method": ck.config.method,
        "preset": ck.config.preset,
        "commit": commit,
        "trained_on": ck.meta.get("trained_on"),
        "sha256": ck.sha256,
        "seconds": _number(seconds[-1]) if seconds else None,
        "phases": phases,
    }


def record_training(steps: Steps, ckpt: Path, record: Path, commit: str) -> bool:
    """``record`` (``training_record`` as JSON) beside a finished training, once."""
    if record.exists() or steps.dry_run:
        return True
    try:
        doc = training_record(ckpt, commit)
    except CheckpointError as exc:
        steps.say(f"record {ckpt}: FAILED: {exc}")
        return False
    _atomic_write(record, json.dumps(doc) + "\n")
    return True


def _outputs(out: Path, run: Run) -> dict[str, Path]:
    """A cell's outputs, by step: checkpoint, exported model folder, evaluation."""
    folder = run.folder(out)
    return {
        "train": folder / f"{run.method}.pt",
        "export": folder / run.method,
        "eval": folder / f"{run.method}.eval.json",
    }


def steps_left(out: Path, runs: list[Run]) -> dict[str, int]:
    """How many steps of ``runs`` have no output yet, by kind (a collection: no file yet)."""
    left = {"collect": 0, "train": 0, "export": 0, "eval": 0}
    left["collect"] = sum(
        not _data_path(out, t, s).exists() for t, s in dict.fromkeys((r.task, r.seed) for r in runs)
    )
    for run in runs:
        for step, path in _outputs(out, run).items():
            left[step] += not path.exists()
    return left


def one_run(
    steps: Steps,
    run: Run,
    data: Path,
    episodes: int,
    preset_name: str = "fast",
    threads: int | None = None,
    retries: int = 0,
    commit: str = "unknown",
) -> Path | None:
    """Train, record, export and evaluate one cell; its evaluation, or None if a step
    failed (or, in a dry run, is left)."""
    folder = run.folder(steps.out)
    folder.mkdir(parents=True, exist_ok=True)
    outputs = _outputs(steps.out, run)
    ckpt, model, result = outputs["train"], outputs["export"], outputs["eval"]
    if not ckpt.exists() and state_path(ckpt).exists():
        steps.say(f"train {run.label()}: {_interrupted(state_path(ckpt))}")
    ok = steps.run(
        f"train {run.label()}",
        ckpt,
        [
            "civil-train",
            str(data),
            "--method",
            run.method,
            "--preset",
            preset_name,
            "--demos",
            str(run.demos),
            "--seed",
            str(run.seed),
            "--out",
            str(ckpt),
            "--no-progress",
            "--resume",  # an interrupted training goes on from its last epoch
            *([] if threads is None else ["--threads", str(threads)]),
        ],
    )
    ok = ok and record_training(steps, ckpt, folder / f"{run.method}.train.json", commit)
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


# ---------------------------------------------------------------- the archive


def _copy(src: Path, dest: Path) -> None:
    """Copy a file or a folder to ``dest``, replacing what is there only once it is whole."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    if src.is_dir():
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        shutil.rmtree(dest, ignore_errors=True)
        tmp.rename(dest)
    else:
        shutil.copyfile(src, tmp)
        os.replace(tmp, dest)


def archive_recipe(out: Path, dest: Path) -> None:
    if (out / "recipe.json").exists():
        _copy(out / "recipe.json", dest / "recipe.json")


def archive_cell(out: Path, dest: Path, run: Run) -> str | None:
    """Copy one finished cell's evaluation and training record to ``dest`` in ``out``'s
    layout, and its exported model where it is one of ``ARCHIVED_MODELS``; one line saying
    what was copied, or None for a cell not finished."""
    outputs = _outputs(out, run)
    if not outputs["eval"].exists():
        return None
    target = run.folder(dest)
    copied = ["evaluation"]
    _copy(outputs["eval"], target / outputs["eval"].name)
    record = run.folder(out) / f"{run.method}.train.json"
    if record.exists():
        _copy(record, target / record.name)
        copied.append("training record")
    model = outputs["export"]
    if (
        run.demos == ARCHIVED_MODELS["demos"]
        and run.method in ARCHIVED_MODELS["methods"]
        and model.is_dir()
    ):
        _copy(model, target / model.name)
        size = sum(p.stat().st_size for p in model.rglob("*") if p.is_file())
        copied.append(f"ONNX model ({size / 1e6:.1f} MB)")
    return f"archived {run.label()}: {', '.join(copied)} -> {target}"


def archive(out: Path, dest: Path) -> list[str]:
    """``archive_cell`` for every finished cell of ``out``, with the recipe, so that
    ``--report-only --from dest`` reports them without the checkpoints and data."""
    archive_recipe(out, dest)
    lines = []
    for path in sorted(out.glob("*/demos*/seed*/*.eval.json")):
        line = archive_cell(out, dest, Run.of_result(path))
        if line:
            lines.append(line)
    return lines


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
        run = Run.of_result(path)
        doc = json.loads(path.read_text())
        rows.append(
            {
                "task": run.task,
                "demos": run.demos,
                "seed": run.seed,
                "method": run.method,
                **{k: doc.get(k) for k in (*RATES, "episodes", "seen_episodes", "unseen_episodes")},
                "training": _training(path.with_name(path.name.replace(".eval.", ".train."))),
            }
        )
    return rows


def _training(record: Path) -> dict | None:
    """The model a cell evaluated, from its training record: the last phase's kept epoch
    (the weights exported) with its validation numbers, each phase's wall time
    (``phase_seconds``, phase 1 first; None where a record lacks it) and the whole
    training's (``seconds``)."""
    if not record.exists():
        return None
    doc = json.loads(record.read_text())
    phases = doc.get("phases") or []
    last = phases[-1] if phases else {}
    return {
        **last,
        "phase_seconds": [p.get("seconds") for p in phases],
        "seconds": doc.get("seconds"),
    }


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


def _seconds(s: float | None) -> str:
    return "-" if s is None else f"{s:.0f} s"


def cells_table(rows: list[dict]) -> str:
    """One line per cell (task, demonstrations, seed, method): its successes, and the
    training behind it where the cell has a training record: the kept epoch and its
    validation numbers, the wall time of each phase and of the whole training."""
    lines = [
        "| task | demos | seed | method | all | seen | unseen "
        "| kept epoch: val action MSE / first windows | gate right (val) "
        "| phase 1 wall | phase 2 wall | training wall |",
        "| --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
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
        phase_walls = [*(t.get("phase_seconds") or []), None, None][:2]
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
            f"| {'-' if gate is None else f'{gate:.3f}'} | "
            + " | ".join(_seconds(s) for s in (*phase_walls, wall))
            + " |"
        )
    return "\n".join(lines)


def targets(summary: list[dict]) -> list[dict]:
    """The issue's targets, each with its value and whether it holds.

    On pick with 40 demonstrations: CIVIL at ``PICK_UNSEEN`` or more on unseen regions,
    and ``PICK_MARGIN`` or more above BC there. On light and stack, at 40 demonstrations and
    every other size reported: CIVIL's success ahead of BC's by more than the spread over
    seeds, taken as the sum of the two methods' standard deviations (the stricter reading).
    A target whose cells are missing is listed with ``holds`` None, as is the spread where
    either method has fewer than 2 seeds; ``seeds`` is the fewer of the two methods' (CIVIL's
    alone for pick's CIVIL-only target; the issue asks for ``SEEDS_ASKED``). Values not known are None."""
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
                    civil["seeds"] if civil else 0,  # BC's cells do not enter this one
                ),
                (
                    f"CIVIL - BC unseen >= {PICK_MARGIN:.2f}",
                    civil[unseen] - bc[unseen] if both else math.nan,
                    PICK_MARGIN,
                    False,
                    None,
                ),
            ]
        elif task in ("light", "stack"):
            goals = [
                (
                    "CIVIL - BC > spread over seeds",
                    civil["success_rate"] - bc["success_rate"] if both else math.nan,
                    civil["success_std"] + bc["success_std"] if both else math.nan,
                    True,
                    None,
                )
            ]
        else:
            goals = []
        for target, value, threshold, strict, seeds in goals:  # strict: above, not at least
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
                    "seeds": seeds
                    if seeds is not None
                    else min(civil["seeds"] if civil else 0, bc["seeds"] if bc else 0),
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


RESULTS_BEGIN = "<!-- reproduction: begin (generated by bench/reproduce.py --results) -->"
RESULTS_END = "<!-- reproduction: end -->"


def results_section(out: Path, results: Path, rows: list[dict]) -> str:
    """The markdown that ``--results`` puts between the markers: the recipe and commit the
    folder records, the table over seeds, the targets, one line per cell and the figure."""
    recipe = json.loads((out / "recipe.json").read_text()) if (out / "recipe.json").exists() else {}
    summary = summarise(rows)
    command = f"python bench/reproduce.py --report-only --out {out} --results {results}"
    lines = [
        f"Generated by `{command}` from the cells archived in `{out}`: recipe "
        f"`{recipe.get('preset', '?')}` as of {str(recipe.get('commit', '?'))[:7]} (each cell's "
        "training record names the commit it was trained at). Mean ± standard deviation over "
        "seeds; 50 test episodes a cell, seen and unseen target regions apart.",
        "",
        table(summary),
        "",
        targets_table(targets(summary)),
    ]
    if rows:
        lines += ["", cells_table(rows)]
        figure_path = os.path.relpath(out / "figure.png", results.parent)
        lines += ["", f"![success against demonstrations, per method]({figure_path})"]
    return "\n".join(lines)


def write_results(results: Path, section: str) -> None:
    """Replace what stands between ``RESULTS_BEGIN`` and ``RESULTS_END`` in ``results``
    (both must be there, once, in that order) by ``section``; the rest is kept."""
    text = results.read_text()
    begin, end = text.find(RESULTS_BEGIN), text.find(RESULTS_END)
    if begin < 0 or end < begin or text.count(RESULTS_BEGIN) != 1 or text.count(RESULTS_END) != 1:
        raise ValueError(
            f"--results {results}: needs the lines {RESULTS_BEGIN!r} and {RESULTS_END!r}, "
            "once each, in that order"
        )
    head, tail = text[: begin + len(RESULTS_BEGIN)], text[end:]
    _atomic_write(results, f"{head}\n\n{section}\n\n{tail}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--preset",
        choices=PRESETS,
        default="fast",
        help="the recipe every run trains (civil-train --preset; recorded in recipe.json)",
    )
    p.add_argument("--out", type=Path, default=Path("runs/reproduce"))
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS))
    p.add_argument("--demos", nargs="+", type=int, default=[10, 20, 40])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--episodes", type=int, default=50, help="test episodes per evaluation")
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads of each training (default: torch's choice; 1 when two reproductions"
        " share a 2-core machine, where two trainings of 2 threads each lose much to contention)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=10,
        help="episodes of an evaluation stopped by stale frames or missed deadlines (a loaded"
        " machine) that civil-eval runs again, in the whole evaluation (civil-eval --retries;"
        " default 10: beside two trainings and tests, 3 ran out within 14 of 50 episodes)",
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
        help="copy the recipe and each finished cell's evaluation, training record and (40 "
        "demonstrations, civil and bc) exported model to DIR in the same layout: with a run, "
        "as each cell finishes; with --report-only, every finished cell of --out",
    )
    p.add_argument(
        "--results",
        type=Path,
        metavar="FILE",
        help="with --report-only: write the report into FILE (docs/RESULTS.md) between its "
        "reproduction markers, replacing what stands there",
    )
    p.add_argument("--dry-run", action="store_true", help="print the steps left to run")
    return p


def reproduce(args: argparse.Namespace, recipe: dict[str, Any]) -> int:
    """Run every cell the command line asks for; the number of runs that did not finish."""
    steps = Steps(args.out, args.dry_run)
    runs = [
        Run(task, n, seed, method)
        for task in args.tasks
        for seed in args.seeds
        for n in sorted(args.demos, reverse=True)
        for method in args.methods
    ]
    left = steps_left(args.out, runs)
    steps.say(
        f"{sum(left.values())} steps left for {len(runs)} runs: "
        + ", ".join(f"{n} {step}" for step, n in left.items())
        + f" ({args.preset} preset, commit {recipe['commit'][:12]})"
    )
    archiving = args.archive is not None and not args.dry_run
    if archiving:
        archive_recipe(args.out, args.archive)
    failed = 0
    ready: set = set()
    for i, run in enumerate(runs, 1):
        print(f"--- run {i}/{len(runs)}: {run.label()}", flush=True)
        data = dataset(steps, run.task, run.seed, max(args.demos), ready)
        result = None
        if data is not None:
            result = one_run(
                steps, run, data, args.episodes, args.preset, args.threads, args.retries,
                recipe["commit"],
            )  # fmt: skip
        if result is None:
            failed += 1
        elif archiving:
            steps.say(archive_cell(args.out, args.archive, run))
    if failed:
        print(
            f"reproduce: {failed} of {len(runs)} runs did not finish (see {steps.log})",
            file=sys.stderr,
        )
    return failed


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if min(args.demos) < 2 or args.episodes < 1:
        p.error("--demos must be >= 2 (one episode is held out) and --episodes >= 1")
    if args.threads is not None and args.threads < 1:
        p.error("--threads must be >= 1")
    if args.retries < 0:
        p.error("--retries must be >= 0")
    rows = None
    if args.sources:
        if not args.report_only:
            p.error("--from reports over other folders: only with --report-only")
        try:
            rows = collect_sources([parse_source(t) for t in args.sources])
        except ValueError as exc:
            p.error(str(exc))
    if args.results is not None:
        if not args.report_only:
            p.error("--results writes a report: only with --report-only")
        if not args.results.is_file():
            p.error(f"--results {args.results}: no such file")
    if not args.report_only:
        recipe = recipe_of(args.preset, args.methods, source_commit())
        problem = check_recipe(args.out, recipe)
        if problem:
            p.error(problem)
        reproduce(args, recipe)
    report(args.out, rows)
    if args.results is not None:
        try:
            section = results_section(args.out, args.results, rows or collect_results(args.out))
            write_results(args.results, section)
        except ValueError as exc:
            p.error(str(exc))
        print(f"reproduce: the report is in {args.results}")
    if args.archive and args.report_only:
        for line in archive(args.out, args.archive):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
