"""`laif bench demonstrators`: recorded demonstrations played through the offline study, and the method's claims.

The recorded human demonstrations are not in the repository (see the README, "A real person"): the claims on
them run where ``LAIF_DEMONSTRATIONS`` names a folder of recordings. The bench's own path (a recording read from
its CSV, every variant, the targets) runs on a recording written here from the simulated variable person.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest

from laif.bench import demonstrators
from laif.common.human import HumanSettings, demonstrations, load_demonstrations
from laif.simulation.paper3d import Paper3DSettings

pytestmark = pytest.mark.slow


def write_recording(path: Path, repetitions: int, seed: int) -> None:
    """The simulated variable person sampled at 200 Hz into the recording CSV format."""
    people = demonstrations(
        Paper3DSettings().path, HumanSettings(kind="variable"), repetitions, np.random.default_rng([seed, 7])
    )
    with path.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(["t_s", "x_m", "y_m", "z_m", "repetition"])
        for number, person in enumerate(people, start=1):
            t = np.arange(0.0, person.duration_s + 0.5, 0.005)
            for time, point in zip(t, person.position(t), strict=True):
                writer.writerow([f"{time:.3f}", *(f"{v:.6f}" for v in point), number])


def test_the_bench_reads_recordings_and_reports_every_variant(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_recording(tmp_path / "written.csv", repetitions=3, seed=11)
    monkeypatch.setenv("LAIF_DEMONSTRATIONS", str(tmp_path))
    result = demonstrators.run(quick=True)
    assert list(result["recorded"]) == ["written"] and list(result["simulated"]) == ["variable_seed_0"]
    for group in (result["recorded"]["written"], result["simulated"]["variable_seed_0"]):
        assert set(group) == {"identified", "clock", "paper_noise"}
        identified = group["identified"]
        assert all(len(identified[name]) == 3 for name in demonstrators.FIGURES)
        # The identified noise and the spread: consistent from repetition 2 on (3-D: NEES expectation 3; one
        # repetition of the simulated person reaches 7), far more than on the clock; and the skill improves.
        nees = np.array(identified["nees_mean"][1:])
        assert 1.0 <= nees.mean() <= 6.0 and nees.max() < 10.0
        assert nees.mean() < 0.5 * np.mean(group["clock"]["nees_mean"][1:])
        assert identified["skill_error_m"][2] < identified["skill_error_m"][0]
        # The paper's conservative noise: never overconfident.
        assert all(nees < 1.5 for nees in group["paper_noise"]["nees_mean"])
    assert set(result["targets_met"]) == {
        f"written_{target}"
        for target in (
            "nees_1_to_6_from_rep_2",
            "live_last_le_1.1x_rep_3",
            "live_last_le_1.5x_simulated",
            "duration_error_le_0.5s",
            "spread_within_30pc",
        )
    }


@pytest.mark.skipif(
    not os.environ.get("LAIF_DEMONSTRATIONS"),
    reason="set LAIF_DEMONSTRATIONS to a folder of recorded demonstrations (CSV)",
)
def test_on_recorded_demonstrations_the_skill_improves_and_the_spread_is_estimated() -> None:
    """What holds on the recorded motions tried (UCI Character Trajectories b, d, e, s; README)."""
    found = demonstrators.recordings()
    assert found, f"no CSV in LAIF_DEMONSTRATIONS={os.environ['LAIF_DEMONSTRATIONS']!r}"
    settings = demonstrators.variants()["identified"]
    nees: list[float] = []
    for name, path in found.items():
        people = load_demonstrations(path)
        repetitions = min(len(people), 5)
        figures = demonstrators.figures(
            demonstrators.simulate_paper3d(repetitions, "no_occlusion", settings, True, 0, people), people, settings
        )
        skill = figures["skill_error_m"]
        assert skill[-1] < 0.6 * skill[0], (name, skill)
        spread, empirical = figures["person_spread_m"][-1], figures["person_spread_empirical_m"][-1]
        assert abs(spread - empirical) <= 0.3 * empirical, (name, spread, empirical)
        nees.extend(figures["nees_mean"][1:])
    # Consistent over the recordings (3-D: expectation 3) but for a few repetitions: a cusp or an outlier
    # repetition makes one motion's repetition overconfident (b: 8, s: 43; README, "A real person").
    assert 1.0 <= float(np.median(nees)) <= 6.0, nees
