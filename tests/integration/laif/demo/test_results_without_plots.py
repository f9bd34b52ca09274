"""A run's results come before its figures: without matplotlib (a robot PC installed with ``'.[robot,lab]'``,
no ``plots`` extra) ``laif experiment`` and the demo still write ``summary.json``, and one line names the extra
that draws the figures. On synthetic repetition logs: no cell runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from laif.demo import run
from laif.demo.analysis import RepetitionLog
from laif.demo.run import DemoOptions, run_demo
from laif.tools.experiment import report
from support.session import make_log


@pytest.fixture()
def logs() -> list[RepetitionLog]:
    return [make_log(1, np.eye(3) / 3, 1e4 * np.eye(3)), make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3)]


@pytest.fixture()
def no_matplotlib(monkeypatch: pytest.MonkeyPatch) -> None:
    """``import matplotlib`` fails, as where it is not installed (None in sys.modules stops the import)."""
    monkeypatch.setitem(sys.modules, "matplotlib", None)


def assert_names_the_plots_extra(lines: list[str]) -> None:
    assert len(lines) == 1, lines
    assert "no figures: matplotlib cannot be imported" in lines[0] and "pip install '.[plots]'" in lines[0]


@pytest.mark.usefixtures("no_matplotlib")
def test_the_experiment_writes_its_results_and_one_line_names_the_plots_extra(
    tmp_path: Path, logs: list[RepetitionLog], capsys: pytest.CaptureFixture[str]
) -> None:
    lines: list[str] = []
    assert report(tmp_path / "run", "lab", "table_curve", logs, False, lines.append) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["cell"] == "lab" and [row["rep"] for row in summary["rows"]] == [1, 2]
    assert len(summary["theorem1_fraction_of_ticks"]) == 1
    assert_names_the_plots_extra(lines)
    out = capsys.readouterr().out
    assert "lab/table_curve" in out and f"run folder: {tmp_path / 'run'}" in out and "figures:" not in out
    assert not list((tmp_path / "run").glob("*.png"))

    lines.clear()
    assert report(tmp_path / "json", "lab", "table_curve", logs, True, lines.append) == 0
    assert [row["rep"] for row in json.loads(capsys.readouterr().out)] == [1, 2]  # stdout: the rows alone
    assert (tmp_path / "json" / "summary.json").is_file()
    assert_names_the_plots_extra(lines)


@pytest.mark.usefixtures("no_matplotlib")
def test_the_demo_writes_every_experiment_s_results_and_says_once_that_figures_need_the_plots_extra(
    tmp_path: Path, logs: list[RepetitionLog], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(run, "run_experiment", lambda _experiment, _options, _progress: logs)
    lines: list[str] = []
    result = run_demo(DemoOptions(out=tmp_path, identify_noise_s=0.0), lines.append)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(row["experiment"], row["rep"]) for row in summary["rows"]] == [
        ("no_occlusion", 1),
        ("no_occlusion", 2),
        ("occlusion", 1),
        ("occlusion", 2),
    ]
    assert result.rows == summary["rows"] and result.figures == []
    assert_names_the_plots_extra(lines)


def test_with_matplotlib_the_figures_follow_the_results(
    tmp_path: Path, logs: list[RepetitionLog], capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    lines: list[str] = []
    assert report(tmp_path, "lab", "table_curve", logs, False, lines.append) == 0
    assert lines == [] and (tmp_path / "summary.json").is_file()
    out = capsys.readouterr().out
    assert out.index("lab/table_curve") < out.index("figures: ") < out.index("run folder")
    assert (tmp_path / "summary_table_curve.png").stat().st_size > 10_000
