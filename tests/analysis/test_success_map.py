"""civil.analysis.success_map: episodes binned by the target's distance from the seen regions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from civil.analysis import success_map


def _write(path: Path, episodes: list[tuple[float, float, bool]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    eps = [{"seed": i, "success": ok, "target_xy": [x, y]} for i, (x, y, ok) in enumerate(episodes)]
    path.write_text(json.dumps({"episodes": len(eps), "per_episode": eps}))
    return path


def test_episodes_fall_in_the_bin_of_their_distance_and_methods_pool(
    tmp_path: Path, capsys
) -> None:
    # pick's seen regions: x 0.40-0.55, |y| 0.12-0.25
    a = _write(
        tmp_path / "pick/demos40/seed0/civil.eval.json",
        [
            (0.45, 0.20, True),  # inside the left region: seen
            (0.45, -0.15, False),  # inside the right one
            (0.58, 0.20, True),  # 3 cm beyond x = 0.55
            (0.45, 0.05, False),  # 7 cm from y = 0.12
            (0.45, 0.0, False),  # 12 cm from both: the strip between them
        ],
    )
    b = _write(tmp_path / "pick/demos40/seed1/civil.eval.json", [(0.45, 0.01, True)])
    assert success_map.main([str(a), str(b), "--json", "--plot", str(tmp_path / "m.png")]) == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rows["seed0/civil"] == {
        "seen": [1, 2],
        "<5 cm": [1, 1],
        "5-10 cm": [0, 1],
        ">10 cm": [0, 1],
    }
    assert rows["seed1/civil"][">10 cm"] == [1, 1]
    assert rows["civil (2 evaluations)"][">10 cm"] == [1, 2]
    assert (tmp_path / "m.png").stat().st_size > 1000


def test_an_evaluation_without_episodes_is_refused_in_one_line(tmp_path: Path, capsys) -> None:
    old = tmp_path / "old.eval.json"
    old.write_text(json.dumps({"success_rate": 0.5, "episodes": 2}))
    assert success_map.main([str(old)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no per_episode list" in err[0]
    bad = _write(tmp_path / "bad.eval.json", [(0.45, 0.2, True)])
    bad.write_text(bad.read_text().replace('"success": true', '"success": "yes"'))
    assert success_map.main([str(bad)]) == 2
    assert "without target_xy and success" in capsys.readouterr().err


@pytest.mark.parametrize("task", ["pick", "light", "stack"])
def test_every_task_has_seen_regions_that_its_seen_scenarios_stand_in(task) -> None:
    from civil.sim_robot.tasks import sample_scenario

    for seed in range(40):
        s = sample_scenario(task, "test", seed)
        target = next(o for o in s.scene.objects if o.name == s.target)
        assert (success_map.bin_of(task, list(target.position[:2])) == "seen") is s.seen
