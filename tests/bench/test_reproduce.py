"""The reproduction script's resumable steps and its report (table, JSON, figure)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_a_step_runs_once_and_is_skipped_when_its_output_exists(reproduce, tmp_path: Path) -> None:
    steps = reproduce.Steps(tmp_path / "out", dry_run=False)
    result = tmp_path / "r.eval.json"
    counter = tmp_path / "count"
    code = (
        f"import pathlib; p = pathlib.Path({str(counter)!r}); "
        "p.write_text(str(int(p.read_text() or 0) + 1) if p.exists() else '1'); "
        "print('progress'); print('{\"success_rate\": 0.5}')"
    )
    assert steps.run("eval", result, [sys.executable, "-c", code])
    assert json.loads(result.read_text()) == {"success_rate": 0.5}
    assert steps.run("eval", result, [sys.executable, "-c", code])  # resumed: skipped
    assert counter.read_text() == "1"
    failing = [sys.executable, "-c", "import sys; sys.exit('civil-eval: no such model')"]
    assert not steps.run("eval", tmp_path / "other.eval.json", failing)
    assert not (tmp_path / "other.eval.json").exists()
    log = (tmp_path / "out" / "reproduce.log").read_text()
    assert "done before" in log and "FAILED (exit 1): civil-eval: no such model" in log


def test_tools_come_from_the_running_environment_without_path(
    reproduce, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))  # as with an unactivated .venv
    steps = reproduce.Steps(tmp_path / "out", dry_run=False)
    assert steps.run("collect", None, ["civil-collect", "--help"])
    assert not steps.run("collect", None, ["civil-no-such-tool", "--help"])
    log = (tmp_path / "out" / "reproduce.log").read_text()
    assert "FAILED: civil-no-such-tool is not installed beside" in log


def test_a_seeds_collection_waits_for_another_holding_its_lock(reproduce, tmp_path: Path) -> None:
    import fcntl
    import threading

    steps = reproduce.Steps(tmp_path, dry_run=True)
    lock = tmp_path / "pick" / "seed3-data.hdf5.lock"
    lock.parent.mkdir(parents=True)
    done = threading.Event()
    with lock.open("a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        worker = threading.Thread(
            target=lambda: (reproduce.dataset(steps, "pick", 3, 4, set()), done.set())
        )
        worker.start()
        assert not done.wait(0.5)  # held by "another reproduction": the collection waits
        fcntl.flock(held, fcntl.LOCK_UN)
    assert done.wait(10)
    worker.join()
    assert (
        "collect pick seed=3 (4 demos + 4 play): would run civil-collect"
        in (tmp_path / "reproduce.log").read_text()
    )


def _result(out: Path, task: str, demos: int, seed: int, method: str, unseen: float) -> None:
    folder = out / task / f"demos{demos}" / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    doc = {
        "success_rate": unseen,
        "seen_success_rate": 1.0,
        "unseen_success_rate": unseen,
        "episodes": 50,
        "seen_episodes": 10,
        "unseen_episodes": 40,
    }
    (folder / f"{method}.eval.json").write_text(json.dumps(doc))


def test_report_gives_mean_and_spread_over_seeds(reproduce, tmp_path: Path) -> None:
    for seed, (civil, bc) in enumerate([(0.8, 0.2), (0.9, 0.4), (1.0, 0.3)]):
        _result(tmp_path, "pick", 40, seed, "civil", civil)
        _result(tmp_path, "pick", 40, seed, "bc", bc)
    _result(tmp_path, "light", 10, 0, "civil", 0.5)
    summary = reproduce.report(tmp_path)
    by = {(e["task"], e["demos"], e["method"]): e for e in summary}
    civil = by[("pick", 40, "civil")]
    assert civil["seeds"] == 3
    assert civil["unseen_success_rate"] == pytest.approx(0.9)
    assert civil["unseen_success_std"] == pytest.approx(0.1)
    assert by[("pick", 40, "bc")]["unseen_success_rate"] == pytest.approx(0.3)
    assert by[("light", 10, "civil")]["seeds"] == 1
    table = (tmp_path / "table.md").read_text()
    assert "| pick | 40 | civil | 3 | 0.90 ± 0.10 | 1.00 ± 0.00 | 0.90 ± 0.10 |" in table
    assert "| light | 10 | civil | 1 | 0.50 | 1.00 | 0.50 |" in table
    no_record = "| light | 10 | 0 | civil | 25/50 | 10/10 | 20/40 | - | - | - | - | - |"
    assert no_record in table
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert (tmp_path / "figure.png").stat().st_size > 5000


def test_the_figures_bars_stop_at_the_rates_bounds(reproduce) -> None:
    """Light's seen CIVIL, 0.94 +- 0.08 over two seeds, gets a bar up to 1.0, not 1.02; one
    seed (no spread) gets none."""
    below, above = reproduce.spread_bars([0.94, 0.03, 0.5, 0.3], [0.08, 0.04, 0.1, math.nan])
    assert below == pytest.approx([0.08, 0.03, 0.1, 0.0])
    assert above == pytest.approx([0.06, 0.04, 0.1, 0.0])


def test_report_says_whether_each_target_holds(reproduce, tmp_path: Path) -> None:
    """Pick at 40: CIVIL 0.9 on unseen regions, 0.6 above BC. Light: CIVIL 0.85 ± 0.07
    against BC 0.05 ± 0.07 holds; stack: 0.55 ± 0.35 against 0.15 ± 0.07, a margin of 0.4
    inside the spread of 0.42, does not. Light at 10: one seed, no spread to compare."""
    for seed, (civil, bc) in enumerate([(0.8, 0.2), (0.9, 0.4), (1.0, 0.3)]):
        _result(tmp_path, "pick", 40, seed, "civil", civil)
        _result(tmp_path, "pick", 40, seed, "bc", bc)
    for seed, (light, dark, stack, low) in enumerate([(0.8, 0.0, 0.3, 0.1), (0.9, 0.1, 0.8, 0.2)]):
        _result(tmp_path, "light", 40, seed, "civil", light)
        _result(tmp_path, "light", 40, seed, "bc", dark)
        _result(tmp_path, "stack", 40, seed, "civil", stack)
        _result(tmp_path, "stack", 40, seed, "bc", low)
    _result(tmp_path, "light", 10, 0, "civil", 0.5)
    _result(tmp_path, "light", 10, 0, "bc", 0.1)
    reproduce.report(tmp_path)
    rows = json.loads((tmp_path / "targets.json").read_text())
    got = {(r["task"], r["demos"], r["target"]): r for r in rows}
    assert len(got) == len(rows) == 5
    unseen = got[("pick", 40, "CIVIL unseen >= 0.80")]
    assert unseen["value"] == pytest.approx(0.9) and unseen["holds"] and unseen["seeds"] == 3
    lead = got[("pick", 40, "CIVIL - BC unseen >= 0.30")]
    assert lead["value"] == pytest.approx(0.6) and lead["holds"]
    light = got[("light", 40, "CIVIL - BC > spread over seeds")]
    assert light["value"] == pytest.approx(0.8) and light["threshold"] == pytest.approx(
        0.1414, 1e-3
    )
    assert light["holds"] is True and light["seeds"] == 2
    stack = got[("stack", 40, "CIVIL - BC > spread over seeds")]
    assert stack["value"] == pytest.approx(0.4) and stack["holds"] is False
    one = got[("light", 10, "CIVIL - BC > spread over seeds")]
    assert one["value"] == pytest.approx(0.4) and one["threshold"] is None and one["holds"] is None
    table = (tmp_path / "table.md").read_text()
    assert "| stack | 40 | CIVIL - BC > spread over seeds | 0.40 | 0.42 | no | 2 |" in table
    assert "| pick | 40 | CIVIL unseen >= 0.80 | 0.90 | 0.80 | yes | 3 |" in table


def test_report_lists_the_targets_no_run_has_reached_yet(reproduce, tmp_path: Path) -> None:
    _result(tmp_path, "stack", 40, 0, "civil", 0.7)
    reproduce.report(tmp_path)
    rows = json.loads((tmp_path / "targets.json").read_text())
    assert [(r["task"], r["holds"], r["seeds"]) for r in rows] == [
        ("pick", None, 0),
        ("pick", None, 0),
        ("light", None, 0),
        ("stack", None, 0),
    ]
    assert (
        "| pick | 40 | CIVIL unseen >= 0.80 | - | 0.80 | - | 0 |"
        in (tmp_path / "table.md").read_text()
    )


def test_a_report_over_folders_takes_each_methods_cells_from_where_it_is_told(
    reproduce, tmp_path: Path, capsys
) -> None:
    """CIVIL with the gate in one folder, BC in another that also holds an older CIVIL:
    the combined report takes the methods each folder is named with, and refuses a cell
    that two folders would both give."""
    gate, plain, out = tmp_path / "gate", tmp_path / "plain", tmp_path / "both"
    for seed, (civil, old, bc) in enumerate([(0.8, 0.1, 0.0), (0.9, 0.2, 0.1)]):
        _result(gate, "stack", 40, seed, "civil", civil)
        _result(plain, "stack", 40, seed, "civil", old)
        _result(plain, "stack", 40, seed, "bc", bc)
    assert (
        reproduce.main(
            ["--report-only", "--out", str(out), "--from", f"{gate}:civil", f"{plain}:bc"]
        )
        == 0
    )
    table = (out / "table.md").read_text()
    assert "| stack | 40 | civil | 2 | 0.85 ± 0.07 | 1.00 ± 0.00 | 0.85 ± 0.07 |" in table
    assert "| stack | 40 | bc | 2 | 0.05 ± 0.07 |" in table
    assert (out / "figure.png").stat().st_size > 5000
    assert not (gate / "table.md").exists() and not (plain / "table.md").exists()
    for bad, says in (
        ([f"{gate}", f"{plain}"], "stack N=40 seed=0 civil is in both"),
        ([f"{plain}:bc,dagger"], "not dagger"),
        ([f"{tmp_path / 'nowhere'}"], "no folder"),
    ):
        with pytest.raises(SystemExit) as exc:
            reproduce.main(["--report-only", "--out", str(out), "--from", *bad])
        assert exc.value.code == 2
        assert says in capsys.readouterr().err
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(out), "--from", f"{gate}:civil"])
    assert "only with --report-only" in capsys.readouterr().err


def test_evaluations_run_again_episodes_a_loaded_machine_stopped(reproduce, tmp_path: Path) -> None:
    out = tmp_path / "out"
    steps = reproduce.Steps(out, dry_run=True)
    run = reproduce.Run("pick", 40, 0, "civil")
    folder = run.folder(out)
    folder.mkdir(parents=True)
    (folder / "civil.pt").write_bytes(b"trained")  # train and export done before
    (folder / "civil").mkdir()
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, retries=3) is None
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert "would run civil-eval" in last and "--retries 3 --json" in last
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(out), "--retries", "-1", "--dry-run"])
    assert exc.value.code == 2


def test_a_training_interrupted_before_is_said_to_go_on(reproduce, tmp_path: Path) -> None:
    import torch

    from civil.trainer.config import preset
    from civil.trainer.state import TrainingState, save_state, state_path

    steps = reproduce.Steps(tmp_path / "out", dry_run=True)
    run = reproduce.Run("light", 40, 0, "civil")
    state = state_path(run.folder(steps.out) / "civil.pt")
    cfg = preset("fast", "civil")
    save_state(  # what a training stopped after its 31st epoch left (weights aside)
        state,
        TrainingState(1, 30, cfg, {}, {}, {}, {}, 0.5, {}, {}, {}, torch.get_rng_state(), 3100.0),
    )
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50) is None
    log = (steps.out / "reproduce.log").read_text()
    assert "interrupted after epoch 31 of 70 of phase 1 (3100 s); goes on from there" in log
    assert "would run civil-train" in log and "--resume" in log
    state.write_bytes(b"damaged")
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50) is None
    assert "its state cannot be continued" in (steps.out / "reproduce.log").read_text()


def _head() -> str:
    import subprocess

    return subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()


def test_a_training_runs_the_named_preset_and_only_operational_flags(
    reproduce, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    steps = reproduce.Steps(out, dry_run=True)
    run = reproduce.Run("light", 40, 0, "bc")
    ckpt = run.folder(out) / "bc.pt"
    data = tmp_path / "data.hdf5"
    assert reproduce.one_run(steps, run, data, 50) is None
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith(
        f"train light N=40 seed=0 bc: would run civil-train {data} --method bc --preset fast "
        f"--demos 40 --seed 0 --out {ckpt} --no-progress --resume"
    ), last
    assert reproduce.one_run(steps, run, data, 50, preset_name="paper", threads=1) is None
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith(
        f"civil-train {data} --method bc --preset paper --demos 40 --seed 0 --out {ckpt} "
        "--no-progress --resume --threads 1"
    ), last


def test_a_folder_records_its_preset_and_refuses_another(reproduce, tmp_path: Path, capsys) -> None:
    """recipe.json holds the preset's config of each method the folder trains, the commit and
    the collections' tails; a resumed folder whose preset config has changed since (here
    edited in the file, as an older preset would have written it) is refused with the
    first field that differs; another commit is no reason to refuse."""
    from civil.trainer.config import preset

    out = tmp_path / "out"
    dry = ["--out", str(out), "--tasks", "pick", "--demos", "40", "--seeds", "0", "--dry-run"]
    assert reproduce.main([*dry, "--methods", "civil"]) == 0
    path = out / "recipe.json"
    recorded = json.loads(path.read_text())
    assert recorded["preset"] == "fast" and recorded["commit"] == _head()
    assert list(recorded["configs"]) == ["civil"]
    assert recorded["configs"]["civil"] == json.loads(json.dumps(preset("fast", "civil").to_dict()))
    assert recorded["configs"]["civil"]["encoder_epochs"] == 30
    assert recorded["success_tail"] == {"stack": 5}
    log = (out / "reproduce.log").read_text()
    assert "4 steps left for 1 runs: 1 collect, 1 train, 1 export, 1 eval (fast preset" in log

    assert reproduce.main([*dry, "--methods", "civil", "bc"]) == 0  # bc added, civil kept
    recorded = json.loads(path.read_text())
    assert list(recorded["configs"]) == ["civil", "bc"]
    assert recorded["configs"]["bc"]["model"]["marker_select"] is False

    recorded["commit"] = "0" * 40  # started at another commit: resumes, keeps its commit
    path.write_text(json.dumps(recorded))
    assert reproduce.main([*dry, "--methods", "civil"]) == 0
    assert json.loads(path.read_text())["commit"] == "0" * 40

    for section, field, old, says in (
        ("train", "first_window_weight", 10.0, "train.first_window_weight: 10.0 then, 0.0 now"),
        ("model", "marker_select", False, "model.marker_select: False then, True now"),
    ):
        changed = json.loads(json.dumps(recorded))
        config = changed["configs"]["civil"]
        (config if section == "train" else config["model"])[field] = old
        path.write_text(json.dumps(changed))
        with pytest.raises(SystemExit) as exc:
            reproduce.main([*dry, "--methods", "civil"])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "use another --out" in err and says in err, err
        last = err.strip().splitlines()[-1]  # one line: the folder, the method, the field
        assert str(out) in last and "for civil" in last and says in last, last
    # A setting since retired, at the value this version keeps, is the same recipe; at
    # another it is refused by name.
    retired = json.loads(json.dumps(recorded))
    retired["configs"]["civil"]["causal_policy_epochs"] = 0
    path.write_text(json.dumps(retired))
    assert reproduce.main([*dry, "--methods", "civil"]) == 0
    retired["configs"]["civil"]["causal_policy_epochs"] = 20
    path.write_text(json.dumps(retired))
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*dry, "--methods", "civil"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "causal_policy_epochs=20" in err and "research-r34" in err
    path.write_text(json.dumps(recorded))
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*dry, "--methods", "civil", "--preset", "paper"])
    assert exc.value.code == 2 and "with the fast preset, not paper" in capsys.readouterr().err
    tail = dict(recorded, success_tail={})  # data collected before stack kept the release
    path.write_text(json.dumps(tail))
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*dry, "--methods", "civil"])
    assert exc.value.code == 2 and "success tail ({} then" in capsys.readouterr().err
    path.write_text(json.dumps({"epochs": 100, "chunk": 4}))  # an earlier script's recipe
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*dry, "--methods", "civil"])
    assert exc.value.code == 2 and "no preset recorded" in capsys.readouterr().err


def test_the_commit_is_unknown_outside_a_repository(reproduce, tmp_path: Path, monkeypatch):
    assert reproduce.source_commit() == _head()
    monkeypatch.setattr(reproduce, "__file__", str(tmp_path / "reproduce.py"))
    assert reproduce.source_commit() == "unknown"


def _checkpoint(path: Path, method: str, history: dict) -> None:
    """A checkpoint of an untrained model with ``history``, as civil-train saves one."""
    from civil.trainer.checkpoint import save_checkpoint
    from civil.trainer.config import preset
    from civil.trainer.model import CivilModel

    config = preset("fast", method)
    model = CivilModel(config.model, with_causal=config.switches.phase2)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"task": "pick", "trained_on": "cpu (avx2, 2 threads), float32"}
    save_checkpoint(path, model, config, meta, history)


NAN = float("nan")
HISTORY = {  # phase 1 ends at 30 s, phase 2 at 55 s
    "epoch": [0, 1, 2, 10, 11],
    "phase": [1, 1, 1, 2, 2],
    "val_select": [0.5, 0.3, 0.4, 0.2, 0.25],
    "val_action_mse": [0.6, 0.35, 0.3, 0.35, 0.35],
    "val_policy_first": [2.0, 1.5, 1.4, 1.5, 1.5],
    "val_causal": [NAN, NAN, NAN, 0.2, 0.25],
    "val_gate_accuracy": [NAN] * 5,
    "seconds": [10.0, 20.0, 30.0, 40.0, 55.0],
}


def test_a_training_record_keeps_each_phases_epoch_and_time_and_an_archive_reports_it(
    reproduce, tmp_path: Path, capsys
) -> None:
    """The record of a two-phase training names, per phase, the epoch with the lowest
    selection score (not the last, nor the lowest action MSE), its validation numbers and
    the phase's wall time, and the commit, preset and device; the archive copies it with
    the results, not the checkpoint, and a report over the archive gives the cell."""
    out = tmp_path / "out"
    folder = out / "pick" / "demos40" / "seed0"
    ckpt = folder / "civil.pt"
    _checkpoint(ckpt, "civil", HISTORY)
    steps = reproduce.Steps(out, dry_run=False)
    record = folder / "civil.train.json"
    assert reproduce.record_training(steps, ckpt, record, "abc123")
    doc = json.loads(record.read_text())
    assert doc["method"] == "civil" and doc["seconds"] == 55.0
    assert doc["commit"] == "abc123" and doc["preset"] == "fast"
    assert doc["trained_on"] == "cpu (avx2, 2 threads), float32"
    assert doc["phases"] == [
        {
            "phase": 1,
            "epochs": 3,
            "kept_epoch": 1,
            "val_action_mse": 0.35,
            "val_policy_first": 1.5,
            "val_causal": None,
            "val_gate_accuracy": None,
            "seconds": 30.0,
        },
        {
            "phase": 2,
            "epochs": 2,
            "kept_epoch": 10,
            "val_action_mse": 0.35,
            "val_policy_first": 1.5,
            "val_causal": 0.2,
            "val_gate_accuracy": None,
            "seconds": 25.0,
        },
    ]
    broken = folder / "bc.pt"
    broken.write_bytes(b"not a checkpoint")
    assert not reproduce.record_training(steps, broken, folder / "bc.train.json", "abc123")
    assert not (folder / "bc.train.json").exists()
    assert "record" in (out / "reproduce.log").read_text().splitlines()[-1]

    _result(out, "pick", 40, 0, "civil", 0.9)
    (out / "recipe.json").write_text(json.dumps({"preset": "fast"}) + "\n")
    kept = tmp_path / "kept"
    assert reproduce.main(["--report-only", "--out", str(out), "--archive", str(kept)]) == 0
    said = capsys.readouterr().out.strip().splitlines()
    assert said[-1] == (
        f"archived pick N=40 seed=0 civil: evaluation, training record -> {kept}/pick/demos40/seed0"
    )
    copied = sorted(p.relative_to(kept).as_posix() for p in kept.rglob("*") if p.is_file())
    assert copied == [
        "pick/demos40/seed0/civil.eval.json",
        "pick/demos40/seed0/civil.train.json",
        "recipe.json",
    ]
    again = tmp_path / "again"
    assert reproduce.main(["--report-only", "--out", str(again), "--from", f"{kept}:civil"]) == 0
    text = (again / "table.md").read_text()
    assert "| pick | 40 | civil | 1 | 0.90 | 1.00 | 0.90 |" in text
    # the cell's line: successes, phase 2's kept epoch (the weights exported), the walls
    assert (
        "| pick | 40 | 0 | civil | 45/50 | 10/10 | 36/40 | 10: 0.350 / 1.500 | - "
        "| 30 s | 25 s | 55 s |" in text
    )


def _exported(folder: Path, method: str) -> None:
    """What civil-export leaves for a cell (files the archive only copies)."""
    model = folder / method
    model.mkdir(parents=True)
    (model / "policy.onnx").write_bytes(b"\0" * 4096)
    (model / "meta.json").write_text('{"rate_hz": 10}')


def test_the_archive_keeps_the_onnx_model_of_40_demonstration_civil_cells_only(
    reproduce, tmp_path: Path
) -> None:
    out, dest = tmp_path / "out", tmp_path / "kept"
    for demos in (40, 20):
        for method in ("civil", "implicit"):
            _result(out, "pick", demos, 0, method, 0.5)
            _exported(out / "pick" / f"demos{demos}" / "seed0", method)
    (out / "recipe.json").write_text('{"preset": "fast"}\n')
    lines = reproduce.archive(out, dest)
    assert len(lines) == 4
    assert (
        f"archived pick N=40 seed=0 civil: evaluation, ONNX model (0.0 MB) -> {dest}"
        in "\n".join(lines)
    )
    copied = sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file())
    assert copied == [
        "pick/demos20/seed0/civil.eval.json",
        "pick/demos20/seed0/implicit.eval.json",
        "pick/demos40/seed0/civil.eval.json",
        "pick/demos40/seed0/civil/meta.json",
        "pick/demos40/seed0/civil/policy.onnx",
        "pick/demos40/seed0/implicit.eval.json",
        "recipe.json",
    ]
    assert (dest / "pick/demos40/seed0/civil/policy.onnx").read_bytes() == b"\0" * 4096
    (out / "pick/demos40/seed0/civil/meta.json").write_text('{"rate_hz": 20}')  # re-exported
    reproduce.archive(out, dest)
    assert (dest / "pick/demos40/seed0/civil/meta.json").read_text() == '{"rate_hz": 20}'
    assert not list(dest.rglob("*.tmp"))


def test_a_run_archives_each_cell_as_it_finishes(
    reproduce, tmp_path: Path, monkeypatch, capsys
) -> None:
    """Cells whose training and export are done (here: a checkpoint of an untrained model
    and an exported folder) get their record, with the commit, and go to the archive with
    the recipe as the run reaches them; the run says how many steps are left."""
    out, dest = tmp_path / "out", tmp_path / "kept"
    data = out / "pick" / "seed0-data.hdf5"
    data.parent.mkdir(parents=True)
    data.write_bytes(b"collected")  # the collection's own completion check is civil-collect's
    monkeypatch.setattr(reproduce, "dataset", lambda steps, task, seed, demos, ready: data)
    for demos in (40, 20):
        folder = out / "pick" / f"demos{demos}" / "seed0"
        _checkpoint(folder / "civil.pt", "civil", HISTORY)
        _exported(folder, "civil")
        _result(out, "pick", demos, 0, "civil", 0.5)
    argv = ["--out", str(out), "--tasks", "pick", "--demos", "20", "40", "--seeds", "0"]
    assert reproduce.main([*argv, "--methods", "civil", "--archive", str(dest)]) == 0
    printed = capsys.readouterr().out
    assert "0 steps left for 2 runs: 0 collect, 0 train, 0 export, 0 eval" in printed
    for demos, model in ((40, ", ONNX model (0.0 MB)"), (20, "")):
        line = (
            f"archived pick N={demos} seed=0 civil: evaluation, training record{model} -> "
            f"{dest}/pick/demos{demos}/seed0"
        )
        assert line in printed
    record = json.loads((dest / "pick/demos40/seed0/civil.train.json").read_text())
    assert record["commit"] == _head() and [p["seconds"] for p in record["phases"]] == [30, 25]
    assert (dest / "pick/demos40/seed0/civil/policy.onnx").is_file()
    assert not (dest / "pick/demos20/seed0/civil").exists()
    assert json.loads((dest / "recipe.json").read_text())["preset"] == "fast"


def test_results_are_written_between_the_markers_and_the_rest_is_kept(
    reproduce, tmp_path: Path, capsys
) -> None:
    """``--results`` replaces what stands between the two markers of a results file with the
    report of ``--out`` (the tables, the targets, each cell, the figure) and keeps the rest;
    a file without the markers is refused in one line and left as it was."""
    out = tmp_path / "cells"
    for seed, (civil, bc) in enumerate([(0.8, 0.2), (0.9, 0.4)]):
        _result(out, "pick", 40, seed, "civil", civil)
        _result(out, "pick", 40, seed, "bc", bc)
    (out / "recipe.json").write_text(json.dumps({"preset": "fast", "commit": "abcdef0123"}))
    docs = tmp_path / "docs"
    docs.mkdir()
    results = docs / "RESULTS.md"
    before = f"# Results\n\nkept above\n\n{reproduce.RESULTS_BEGIN}\nold table\n"
    after = f"{reproduce.RESULTS_END}\n\nkept below\n"
    results.write_text(before + after)
    args = ["--report-only", "--out", str(out), "--results", str(results)]
    assert reproduce.main(args) == 0
    text = results.read_text()
    assert text.startswith("# Results\n\nkept above\n\n") and text.endswith(after)
    assert "old table" not in text
    assert "recipe `fast` as of abcdef0" in text
    assert "| pick | 40 | civil | 2 | 0.85 ± 0.07 |" in text
    assert "| pick | 40 | CIVIL unseen >= 0.80 | 0.85 | 0.80 | yes | 2 |" in text
    assert "| pick | 40 | 1 | bc | 20/50 | 10/10 | 16/40 |" in text
    assert "](../cells/figure.png)" in text and (out / "figure.png").exists()
    assert reproduce.main(args) == 0 and results.read_text() == text  # the same report again

    plain = docs / "PLAIN.md"
    plain.write_text("# no markers\n")
    with pytest.raises(SystemExit):
        reproduce.main(["--report-only", "--out", str(out), "--results", str(plain)])
    assert "needs the lines" in capsys.readouterr().err.strip().splitlines()[-1]
    assert plain.read_text() == "# no markers\n"
    with pytest.raises(SystemExit):
        reproduce.main(["--out", str(out), "--results", str(results)])
    assert "only with --report-only" in capsys.readouterr().err
