"""civil-eval's and civil-run's output around a run: the progress bar, the default plot
name, the summary line. The run itself is replaced by a recorded summary (the real one
is in test_evaluate.py)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import pytest

from civil.runtime import evaluate
from civil.runtime.app import Summary
from civil.runtime.cli import print_summary


def _summary(episodes: int, task: str = "pick") -> Summary:
    s = Summary(task=task, steps=10, tick_ms=[1.0, 2.0], jitter_ms=[0.1])
    for i in range(episodes):
        s.episodes += 1
        s.successes += i % 2
        s.per_episode.append(
            {
                "seed": i,
                "seen": True,
                "success": bool(i % 2),
                "steps": 5,
                "target_xy": None,
                "ended_by": None,
            }
        )
    return s


@pytest.fixture
def fake_run(monkeypatch: pytest.MonkeyPatch) -> None:
    def run_command(
        prog: str,
        args: argparse.Namespace,
        on_episode: Callable[[Summary], None] | None = None,
        on_end: Callable[[], None] | None = None,
    ) -> tuple[int, Summary]:
        for n in range(1, args.episodes + 1):
            if on_episode is not None:
                on_episode(_summary(n))
        if on_end is not None:
            on_end()
        return 0, _summary(args.episodes)

    monkeypatch.setattr(evaluate, "run_command", run_command)


def test_eval_shows_progress_on_stderr_and_one_json_line_on_stdout(
    fake_run: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert evaluate.main(["--episodes", "3", "--json", "--plot", str(tmp_path / "p.png")]) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["episodes"] == 3
    assert "3/3" in err and "successes=1" in err

    assert (
        evaluate.main(["--episodes", "3", "--no-progress", "--plot", str(tmp_path / "p.png")]) == 0
    )
    assert "3/3" not in capsys.readouterr().err


def test_eval_s_default_plot_is_named_after_the_model_s_task(
    fake_run: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    assert evaluate.main(["--episodes", "1", "--no-progress"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval-pick-test.png"]


def test_a_run_that_finished_says_completed(capsys: pytest.CaptureFixture[str]) -> None:
    print_summary(_summary(1), as_json=False)
    out = capsys.readouterr().out
    assert "completed" in out and "None" not in out
    s = _summary(1)
    s.stopped_by = "stale_camera"
    print_summary(s, as_json=False)
    assert "stopped by stale_camera" in capsys.readouterr().out


def test_eval_s_last_line_is_why_the_arm_stopped_after_the_bar(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The progress bar is closed before the stop's line is printed, so that the line is
    the last on stderr (what a script that keeps the last line, as bench/reproduce.py
    does, reports)."""
    from civil.runtime import cli

    def run(_settings, _stop, on_episode) -> Summary:
        on_episode(_summary(1))
        s = _summary(1)
        s.stopped_by, s.stop_detail = "joint_limit", "joint 4 past its limit"
        return s

    monkeypatch.setattr(cli, "run", run)
    assert evaluate.main(["--episodes", "3", "--plot", str(tmp_path / "p.png")]) == 1
    err = capsys.readouterr().err
    assert "1/3" in err  # the bar ran
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert last == "civil-eval: arm stopped (joint_limit): joint 4 past its limit", err
