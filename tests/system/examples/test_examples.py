"""The examples/ scripts run as a researcher runs them: on a recorded session, on a CSV of observations, on the
models they wrote."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

from laif.bench.recording import synthetic_session
from laif.common.geometry import matrix_to_quat_wxyz
from laif.common.human import Demonstrator, HumanSettings, demonstrations
from laif.common.messages import CameraNoise
from laif.common.reference import DEFAULT_STARTS, PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.repetition.offline import CSV_COLUMNS, fuse_repetition, read_observations_csv
from laif.common.scene import SIMULATED_NOISE, TablePath, view_fingertip
from laif.services.fusion.store import ModelStore
from laif.simulation.metrics import skill_against_demonstrations

EXAMPLES = Path(__file__).resolve().parents[3] / "examples"


def people(repetitions: int, seed: int = 0) -> list[Demonstrator]:
    return demonstrations(
        TablePath(duration_s=4.0), HumanSettings(kind="variable"), repetitions, np.random.default_rng([seed, 1])
    )


def write_observations(path: Path, repetitions: int = 3, seed: int = 0) -> None:
    """A fixed camera's observations of the simulated variable person, 14 Hz, with the simulated noise."""
    position, rotation = DEFAULT_STARTS[0].pose(np.array(PIVOT_M))
    quat = matrix_to_quat_wxyz(rotation)
    rng = np.random.default_rng(seed)
    with path.open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(CSV_COLUMNS)
        for rep, person in enumerate(people(repetitions, seed), start=1):
            for t in np.arange(0.0, person.duration_s, 0.072):
                view = view_fingertip(
                    person.position(np.array([t]))[0], position, rotation, ZED2_HD720_PINHOLE, SIMULATED_NOISE, rng
                )
                if view.pixel is not None:
                    depth = "" if np.isnan(view.depth_m) else f"{view.depth_m:.6f}"
                    writer.writerow(
                        [
                            rep,
                            f"{t:.3f}",
                            f"{view.pixel[0]:.3f}",
                            f"{view.pixel[1]:.3f}",
                            depth,
                            *position.round(6),
                            *quat.round(9),
                        ]
                    )


def run(script: str, *args: object) -> str:
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *map(str, args)],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    return done.stdout


def test_the_csv_of_observations_fuses_repetition_by_repetition_with_the_spread(tmp_path: Path) -> None:
    write_observations(tmp_path / "observations.csv")
    out = run("fuse_observations_csv.py", tmp_path / "observations.csv", tmp_path / "store", 3.0, 0.015)
    assert out.count("repetition ") == 3 and "the person's spread" in out
    store = ModelStore(tmp_path / "store")
    assert store.repetitions("offline") == [1, 2, 3] and store.problems == []
    third = store.load("offline", 3)
    assert third.has_spread and third.model is not None and third.stats.person_spread_m is not None
    # The library call the script makes, in-process: the same records, byte for byte.
    records = []
    for observed in read_observations_csv(
        tmp_path / "observations.csv",
        ZED2_HD720_PINHOLE,
        CameraNoise(sigma_u_px=3.0, sigma_v_px=3.0, sigma_depth_m=0.015),
    ):
        records.append(fuse_repetition(observed, records))
    assert [r.encode() for r in records] == [store.load("offline", n).encode() for n in (1, 2, 3)]
    # And the model rolls out: the skill's path, the people's mean (a fixed camera: 15 mm of depth noise).
    rolled = list(csv.DictReader(run("roll_out_model.py", tmp_path / "store", "offline").splitlines()))
    assert len(rolled) > 100 and all(float(r["sigma_m"]) > 0 for r in rolled)
    skill = np.array([[float(r[c]) for c in ("x_m", "y_m", "z_m")] for r in rolled])
    error, _ = skill_against_demonstrations(skill, people(3))
    assert error < 0.01


def test_a_recorded_session_fuses_into_the_live_models(tmp_path: Path) -> None:
    synthetic_session(tmp_path / "session.mcap", tmp_path / "live", reps=2, duration_s=1.0)
    out = run("fuse_recording.py", tmp_path / "session.mcap", tmp_path / "fused")
    assert out.count("the live model, bit for bit") == 2, out
