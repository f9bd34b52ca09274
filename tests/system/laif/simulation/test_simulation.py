"""``laif simulate`` as a process: per-repetition JSON, a variable person, a bad parameter named."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np


def test_cli_prints_per_repetition_json() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "laif", "simulate", "paper2d", "--reps", "2", "--json"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    rows = json.loads(out)
    assert [r["rep"] for r in rows] == [1, 2]
    for key in ("mean_det_P", "max_det_P", "rms_error_m", "nees_mean", "sensor_rotation_rad"):
        assert all(np.isfinite(r[key]) for r in rows)


def test_cli_simulates_a_variable_person_and_names_a_bad_parameter() -> None:
    run = [
        sys.executable,
        "-m",
        "laif",
        "simulate",
        "paper3d",
        "--reps",
        "2",
        "--experiment",
        "no_occlusion",
        "--json",
        "--human",
        "variable",
        "--align",
        "on",
    ]
    rows = json.loads(subprocess.run(run, check=True, capture_output=True, text=True).stdout)
    assert [r["end"] for r in rows] == [None, "phase_end"]
    bad = subprocess.run(run + ["--human-param", "pace_min=-1"], capture_output=True, text=True, check=False)
    assert bad.returncode == 1
    assert bad.stderr.strip().splitlines() == [
        "laif simulate: error: --human-param pace_min = '-1': Input should be greater than 0"
    ]
