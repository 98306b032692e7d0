"""The reproduction script's resumable steps and its report (table, JSON, figure)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[2]


# The recipe's keys beside the epochs that the current preset and collection record.
CURRENT_KEYS = {
    "chunk": 4,
    "pooled": True,
    "precise_norm": True,
    "explicit_from_keypoints": True,
    "success_tail": {"stack": 5},
}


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
    assert "| light | 10 | 0 | civil | 25/50 | 10/10 | 20/40 | - | - | - |" in table  # no record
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


def test_ceiling_probe_sees_positions_carried_over_unseen_frames(ceiling) -> None:
    import torch

    nan = float("nan")
    markers = torch.tensor(
        [[1, 2, 3, 4, 5, 6], [nan] * 6, [7, 8, 9, 1, 1, 1], [nan] * 6, [nan] * 6],
        dtype=torch.float32,
    )
    carried = ceiling.carried_forward(markers, [(0, 3), (3, 2)])
    assert carried[1].tolist() == [1, 2, 3, 4, 5, 6]  # the last reading of its episode
    assert carried[3].tolist() == [0] * 6  # a new episode starts from zeros
    assert ceiling.positions_only(carried)[2].tolist() == [7, 8, 9, 0, 0, 0]


def test_ceiling_holds_each_marker_apart(ceiling) -> None:
    import torch

    nan = float("nan")
    last = torch.arange(12, dtype=torch.float32)
    reading = torch.tensor([*[nan] * 6, *range(20, 26)], dtype=torch.float32)
    held = ceiling.hold(reading, last)  # the first marker out of view, the second seen
    assert held.tolist() == [0, 1, 2, 3, 4, 5, 20, 21, 22, 23, 24, 25]


def test_ceiling_reads_each_demonstrations_light(ceiling, tiny_light_dataset: Path) -> None:
    from civil.dataset.format import Dataset

    lights = ceiling.light_of_demos(tiny_light_dataset)
    with Dataset(tiny_light_dataset) as ds:
        truth = [json.loads(ds.group(n).attrs["scenario"])["light_on"] for n in ds.names()]
    assert lights == [1.0 if on else -1.0 for on in truth] and len(lights) == 4


def test_ceiling_can_pool_the_marker_slots_statistics(ceiling) -> None:
    import torch

    nan = float("nan")
    slot0 = [[0.0] * 6, [2.0] * 6, [nan] * 6]
    slot1 = [[4.0] * 6, [6.0] * 6, [8.0] * 6]
    markers = torch.tensor([a + b for a, b in zip(slot0, slot1, strict=True)])
    frames = SimpleNamespace(markers=markers, episodes=[(0, 2), (2, 1)])
    mean, std = ceiling.pooled_marker_norm(frames, [0, 1])
    pooled = torch.tensor([0.0, 2.0, 4.0, 6.0, 8.0])  # the unseen reading left out
    assert torch.allclose(mean, torch.full((12,), float(pooled.mean())))
    assert torch.allclose(std, torch.full((12,), float(pooled.std())))
    mean, _ = ceiling.pooled_marker_norm(frames, [0])  # the first episode's frames only
    assert torch.allclose(mean, torch.full((12,), 3.0))


def test_ceiling_supervises_only_a_gate_that_chooses(
    ceiling, tiny_light_dataset: Path, capsys
) -> None:
    for extra in ([], ["--marker-tokens"]):  # no gate on the markers to supervise
        with pytest.raises(SystemExit) as exc:
            ceiling.main([str(tiny_light_dataset), "--select-target-weight", "1", *extra])
        assert exc.value.code == 2
        assert "--select-target-weight needs --marker-select" in capsys.readouterr().err


def test_ceiling_can_leave_the_policy_no_choice(ceiling, tiny_light_dataset: Path) -> None:
    import torch

    from civil.dataset.format import Dataset

    marked = ("green button", "blue button")
    slots = ceiling.targets_of_demos(tiny_light_dataset, marked)
    with Dataset(tiny_light_dataset) as ds:
        truth = [json.loads(ds.group(n).attrs["scenario"])["target"] for n in ds.names()]
    assert [marked[i] for i in slots] == truth
    readings = torch.arange(24, dtype=torch.float32).reshape(2, 12)
    second = ceiling.target_everywhere(readings, 1)
    assert second[0].tolist() == [6, 7, 8, 9, 10, 11] * 2
    assert second[1].tolist() == [18, 19, 20, 21, 22, 23] * 2
    assert ceiling.target_everywhere(readings[0], 0).tolist() == [0, 1, 2, 3, 4, 5] * 2


def test_a_folder_keeps_one_training_schedule(reproduce, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    assert reproduce.check_recipe(out, {"epochs": 150}) is None  # recorded
    assert reproduce.check_recipe(out, {"epochs": 150}) is None  # the same: resumes
    assert "use another --out" in reproduce.check_recipe(out, {"epochs": None})
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(out), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "trained with {'epochs': 150}" in capsys.readouterr().err
    steps = reproduce.Steps(out, dry_run=True)
    run = reproduce.Run("light", 40, 0, "bc")
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, epochs=150) is None
    log = (out / "reproduce.log").read_text()
    assert "would run civil-train" in log and "--demos 40 --seed 0" in log
    assert log.rstrip().endswith("--resume --epochs 150")  # an interrupted training goes on
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, threads=1) is None
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith("--no-progress --resume --threads 1") and "--epochs" not in last
    assert (
        reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, first_window_weight=10.0) is None
    )
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith("--no-progress --resume --first-window-weight 10.0")
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, phase1_play_frames=24) is None
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith("--no-progress --resume --phase1-play-frames 24")
    assert (
        reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, marker_select="mixture") is None
    )
    last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
    assert last.endswith("--no-progress --resume --marker-select --select-mixture")
    for choice, options in (
        ("off", "--no-marker-select"),
        ("blend", "--marker-select --no-select-mixture"),
    ):
        assert (
            reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50, marker_select=choice) is None
        )
        last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
        assert last.endswith(f"--no-progress --resume {options}"), last
    bc = reproduce.Run("stack", 40, 0, "bc")  # the gate's label only where markers train
    for method_run, taught in (
        (bc, False),
        (reproduce.Run("stack", 40, 0, "civil"), True),
    ):
        kw = {"marker_select": "mixture", "select_target_weight": 1.0}
        assert reproduce.one_run(steps, method_run, tmp_path / "data.hdf5", 50, **kw) is None
        last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
        assert last.endswith("--select-target-weight 1.0") == taught, last
        kw["route_by_label"] = True
        assert reproduce.one_run(steps, method_run, tmp_path / "data.hdf5", 50, **kw) is None
        last = (out / "reproduce.log").read_text().rstrip().splitlines()[-1]
        assert last.endswith("--select-target-weight 1.0 --route-by-label") == taught, last
        assert ("--route-by-label" in last) == taught, last  # bc: no markers, no route
    with pytest.raises(SystemExit) as exc:
        reproduce.main(
            ["--out", str(tmp_path / "x"), "--select-target-weight", "1", "--marker-select", "off"]
        )
    assert exc.value.code == 2 and "not with --marker-select off" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        reproduce.main(
            ["--out", str(tmp_path / "x"), "--route-by-label", "--marker-select", "blend"]
        )
    assert (
        exc.value.code == 2 and "not with --marker-select off or blend" in capsys.readouterr().err
    )
    routed = tmp_path / "routed"
    argv = ["--out", str(routed), "--tasks", "stack", "--route-by-label", "--dry-run"]
    assert reproduce.main(argv) == 0
    assert json.loads((routed / "recipe.json").read_text())["route_by_label"] is True
    gated = tmp_path / "gated"
    argv = ["--out", str(gated), "--tasks", "stack", "--marker-select", "mixture", "--dry-run"]
    assert reproduce.main(argv) == 0
    assert json.loads((gated / "recipe.json").read_text())["marker_select"] == "mixture"
    with pytest.raises(SystemExit) as exc:  # the same folder without the gate: refused
        reproduce.main(["--out", str(gated), "--tasks", "stack", "--dry-run"])
    assert exc.value.code == 2 and "use another --out" in capsys.readouterr().err
    with_play = tmp_path / "with-play"  # the preset's play frames, recorded
    assert reproduce.main(["--out", str(with_play), "--tasks", "pick", "--dry-run"]) == 0
    assert json.loads((with_play / "recipe.json").read_text())["phase1_play_frames"] == 24
    with pytest.raises(SystemExit) as exc:  # the same folder without them: refused
        reproduce.main(["--out", str(with_play), "--phase1-play-frames", "0", "--dry-run"])
    assert exc.value.code == 2 and "use another --out" in capsys.readouterr().err
    before_play = tmp_path / "before-play"  # a folder trained before phase 1 saw play
    keys = dict(CURRENT_KEYS)
    reproduce.check_recipe(before_play, {"epochs": 100, **keys})
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(before_play), "--tasks", "pick", "--dry-run"])
    assert exc.value.code == 2 and "'phase1_play_frames': 24" in capsys.readouterr().err
    args = ["--out", str(before_play), "--tasks", "pick", "--phase1-play-frames", "0", "--dry-run"]
    assert reproduce.main(args) == 0  # resumes as it was trained
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(with_play), "--phase1-play-frames", "-1", "--dry-run"])
    assert (
        exc.value.code == 2 and "phase1_play_frames must be >= 0, got -1" in capsys.readouterr().err
    )
    weighted = tmp_path / "weighted"
    assert (
        reproduce.main(
            ["--out", str(weighted), "--tasks", "light", "--first-window-weight", "10", "--dry-run"]
        )
        == 0
    )
    recorded = json.loads((weighted / "recipe.json").read_text())
    assert recorded["first_window_weight"] == 10.0 and recorded["pooled"] is True
    assert recorded["precise_norm"] is True and recorded["explicit_from_keypoints"] is True
    assert recorded["success_tail"] == {"stack": 5}
    untailed = tmp_path / "before-tail"  # and one whose stack data ended at the release
    reproduce.check_recipe(untailed, {k: v for k, v in recorded.items() if k != "success_tail"})
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(untailed), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "'success_tail': {'stack': 5}" in capsys.readouterr().err
    before = tmp_path / "before-pooled"  # a folder trained without the pooled features
    reproduce.check_recipe(before, {"epochs": None, "chunk": 4})
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(before), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "'pooled': True" in capsys.readouterr().err
    lagging = tmp_path / "before-precise-norm"  # and one without precise BatchNorm
    reproduce.check_recipe(lagging, {"epochs": None, "chunk": 4, "pooled": True})
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(lagging), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "'precise_norm': True" in capsys.readouterr().err
    one_head = tmp_path / "one-head"  # and one whose explicit features saw the pooled average
    reproduce.check_recipe(
        one_head, {"epochs": None, "chunk": 4, "pooled": True, "precise_norm": True}
    )
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(one_head), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "'explicit_from_keypoints': True" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # the same folder without the weight: refused
        reproduce.main(["--out", str(weighted), "--tasks", "light", "--dry-run"])
    assert exc.value.code == 2 and "use another --out" in capsys.readouterr().err


def test_a_folder_made_when_the_preset_trained_50_epochs_resumes_only_at_50(
    reproduce, tmp_path: Path, capsys
) -> None:
    """Folders recorded "epochs": null for the preset's default, which was 50 then: they
    resume with --epochs 50 and are refused at the preset's 100 (no mixed schedules)."""
    old = tmp_path / "old"
    keys = dict(CURRENT_KEYS)
    reproduce.check_recipe(old, {"epochs": None, **keys})
    args = ["--out", str(old), "--tasks", "pick", "--seeds", "0", "--methods", "bc", "--dry-run"]
    with pytest.raises(SystemExit) as exc:
        reproduce.main(args)
    assert exc.value.code == 2 and "'epochs': 100" in capsys.readouterr().err
    assert reproduce.main([*args, "--epochs", "50", "--phase1-play-frames", "0"]) == 0
    new = tmp_path / "new"
    assert reproduce.main(["--out", str(new), *args[2:]]) == 0
    assert json.loads((new / "recipe.json").read_text())["epochs"] == 100  # the preset's, named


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
    assert "interrupted after epoch 31 of 100 of phase 1 (3100 s); goes on from there" in log
    assert "would run civil-train" in log and "--resume" in log
    state.write_bytes(b"damaged")
    assert reproduce.one_run(steps, run, tmp_path / "data.hdf5", 50) is None
    assert "its state cannot be continued" in (steps.out / "reproduce.log").read_text()


def test_a_training_record_keeps_each_phases_epoch_and_an_archive_reports_it(
    reproduce, tmp_path: Path, capsys
) -> None:
    """The record of a two-phase training names, per phase, the epoch with the lowest
    selection score (not the last, nor the lowest action MSE) and its validation numbers;
    the archive copies it with the results, not the checkpoint, and a report over the
    archive gives the cell."""
    from civil.trainer.checkpoint import save_checkpoint
    from civil.trainer.config import TrainConfig
    from civil.trainer.model import CivilModel

    nan = float("nan")
    config = TrainConfig()
    history = {
        "epoch": [0, 1, 2, 10, 11],
        "phase": [1, 1, 1, 2, 2],
        "val_select": [0.5, 0.3, 0.4, 0.2, 0.25],
        "val_action_mse": [0.6, 0.35, 0.3, 0.35, 0.35],
        "val_policy_first": [2.0, 1.5, 1.4, 1.5, 1.5],
        "val_causal": [nan, nan, nan, 0.2, 0.25],
        "val_gate_accuracy": [nan] * 5,
        "seconds": [10.0, 20.0, 30.0, 40.0, 55.0],
    }
    out = tmp_path / "out"
    folder = out / "pick" / "demos40" / "seed0"
    folder.mkdir(parents=True)
    ckpt = folder / "civil.pt"
    model = CivilModel(config.model, with_causal=config.switches.phase2)
    save_checkpoint(ckpt, model, config, {"task": "pick"}, history)
    steps = reproduce.Steps(out, dry_run=False)
    record = folder / "civil.train.json"
    assert reproduce.record_training(steps, ckpt, record)
    doc = json.loads(record.read_text())
    assert doc["method"] == "civil" and doc["seconds"] == 55.0
    assert doc["phases"] == [
        {
            "phase": 1,
            "epochs": 3,
            "kept_epoch": 1,
            "val_action_mse": 0.35,
            "val_policy_first": 1.5,
            "val_causal": None,
            "val_gate_accuracy": None,
        },
        {
            "phase": 2,
            "epochs": 2,
            "kept_epoch": 10,
            "val_action_mse": 0.35,
            "val_policy_first": 1.5,
            "val_causal": 0.2,
            "val_gate_accuracy": None,
        },
    ]
    broken = folder / "bc.pt"
    broken.write_bytes(b"not a checkpoint")
    assert not reproduce.record_training(steps, broken, folder / "bc.train.json")
    assert not (folder / "bc.train.json").exists()
    assert "record" in (out / "reproduce.log").read_text().splitlines()[-1]

    _result(out, "pick", 40, 0, "civil", 0.9)
    (out / "recipe.json").write_text(json.dumps({"epochs": 100}) + "\n")
    kept = tmp_path / "kept"
    assert reproduce.main(["--report-only", "--out", str(out), "--archive", str(kept)]) == 0
    assert "archived 3 files" in capsys.readouterr().out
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
    # the cell's line: successes, and phase 2's kept epoch (the weights exported)
    assert (
        "| pick | 40 | 0 | civil | 45/50 | 10/10 | 36/40 | 10: 0.350 / 1.500 | - | 55 s |" in text
    )
