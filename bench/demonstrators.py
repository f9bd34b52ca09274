"""``laif bench demonstrators``: the method's claims on recorded human demonstrations and on the simulated person.

Every figure comes from ``laif simulate paper3d``, which runs the lab's repetition pipeline
(:mod:`laif.common.repetition`), with the camera's noise identified as a lab identifies it (a fingertip held
still, :mod:`laif.common.noise`), the person's spread estimated (:mod:`laif.common.spread`), the repetitions
aligned. For comparison, the same on the clock (``clock``) and with the paper's assumed noise model instead of
the identified one (``paper_noise``).

Groups: ``recorded`` holds one entry per recorded motion: every CSV of ``$LAIF_DEMONSTRATIONS`` (or of
``tests/data/demonstrations``; ``t_s, x_m, y_m, z_m, repetition`` on the table, :func:`~laif.common.human.
load_demonstrations`); ``simulated`` the variable person of :mod:`laif.common.human` (seeded). Per motion and
per repetition:

- ``live_rms_error_m``: the estimate fusion published at each tick against the hand at the same instant;
- ``nees_mean``: its normalised error squared (expectation 3);
- ``skill_error_m``: the learned skill's path against the mean of the demonstrations so far, each aligned to it
  by dynamic time warping (a recording has no known phase);
- ``person_spread_m``: the person's spread as estimated (``sqrt(mean tr S)``), and
  ``person_spread_empirical_m``: the true demonstrations' own around their mean, each placed on the reference
  time by the phase map its repetition was trained with (what ``S`` estimates: the spread of the aligned
  repetitions; from two on), and ``person_spread_dtw_m``: the same with each aligned to the skill by dynamic
  time warping instead (the person's spread without the alignment's errors);
- ``repetition_duration_error_s``: when the data said the motion ended, minus when it did (the fingertip within
  ``phase.end_radius_m`` of where it stops from then on).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from laif.common.human import Demonstrator, HumanSettings, demonstrations, load_demonstrations
from laif.common.model import prior_from_record
from laif.simulation.metrics import aligned_spread_m, motion_end_s, skill_against_demonstrations
from laif.simulation.paper3d import Paper3DRepetition, Paper3DSettings, simulate_paper3d

#: Where the recorded demonstrations are when ``LAIF_DEMONSTRATIONS`` is not set.
DEFAULT_RECORDINGS = Path(__file__).resolve().parent.parent / "tests" / "data" / "demonstrations"
FIGURES = (
    "live_rms_error_m",
    "nees_mean",
    "skill_error_m",
    "person_spread_m",
    "person_spread_empirical_m",
    "person_spread_dtw_m",
    "repetition_duration_error_s",
)


def variants() -> dict[str, Paper3DSettings]:
    """The method as the lab runs it, and the two comparisons."""
    base = Paper3DSettings()
    return {
        "identified": base,
        "clock": base.with_repetition(align=False),
        "paper_noise": replace(base, identify_noise_s=0.0),
    }


def recordings() -> dict[str, Path]:
    """The recorded motions: name -> CSV file."""
    folder = Path(os.environ.get("LAIF_DEMONSTRATIONS", DEFAULT_RECORDINGS))
    return {path.stem: path for path in sorted(folder.glob("*.csv"))} if folder.is_dir() else {}


def figures(runs: list[Paper3DRepetition], people: list[Demonstrator], settings: Paper3DSettings) -> dict[str, list]:
    """Per repetition, the figures of the module docstring."""
    tick = settings.repetition.model.tick_s
    radius = settings.repetition.phase.end_radius_m
    out: dict[str, list[Any]] = {name: [] for name in FIGURES}
    reference_ticks = len(runs[0].record.covariances_m2)
    truths = [run.truth_m for run in runs]
    maps = [np.asarray(run.record.phase_map_s) if run.record.phase_map_s else None for run in runs]
    for rep, run in enumerate(runs, start=1):
        skill = prior_from_record(run.record, settings.repetition.model).x1
        assert skill is not None
        skill_error, spread = skill_against_demonstrations(skill[:: max(1, int(round(0.02 / tick)))], people[:rep])
        detected = run.motion_end_s if run.motion_end_s is not None else float(run.t_s[-1])
        out["live_rms_error_m"].append(run.report.rms_error_m)
        out["nees_mean"].append(run.report.nees_mean)
        out["skill_error_m"].append(skill_error)
        out["person_spread_m"].append(run.record.stats.person_spread_m)
        out["person_spread_empirical_m"].append(aligned_spread_m(truths[:rep], maps[:rep], reference_ticks, tick))
        out["person_spread_dtw_m"].append(spread)
        out["repetition_duration_error_s"].append(detected - motion_end_s(people[rep - 1], radius))
    return out


def motion(people: list[Demonstrator], repetitions: int, seed: int) -> dict[str, Any]:
    """Every variant on one motion's demonstrations."""
    return {
        name: figures(simulate_paper3d(repetitions, "no_occlusion", settings, True, seed, people), people, settings)
        for name, settings in variants().items()
    }


def _targets(recorded: dict[str, Any], simulated: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets, on the recorded motions with the identified noise (each motion on its own)."""
    if not recorded:
        return {"recorded_demonstrations": "none found: set LAIF_DEMONSTRATIONS to a folder of CSV files"}
    simulated_last = float(np.mean([m["identified"]["live_rms_error_m"][-1] for m in simulated.values()]))
    checks: dict[str, bool] = {}
    for name, result in recorded.items():
        f = result["identified"]
        nees = np.array(f["nees_mean"][1:])
        live = f["live_rms_error_m"]
        spread, empirical = f["person_spread_m"][-1], f["person_spread_empirical_m"][-1]
        checks[f"{name}_nees_1_to_6_from_rep_2"] = bool(np.all((nees >= 1.0) & (nees <= 6.0)))
        checks[f"{name}_live_last_le_1.1x_rep_3"] = bool(live[-1] <= 1.1 * live[2])
        checks[f"{name}_live_last_le_1.5x_simulated"] = bool(live[-1] <= 1.5 * simulated_last)
        checks[f"{name}_duration_error_le_0.5s"] = bool(np.all(np.abs(f["repetition_duration_error_s"][1:]) <= 0.5))
        checks[f"{name}_spread_within_30pc"] = bool(
            spread is not None and empirical is not None and abs(spread - empirical) <= 0.3 * empirical
        )
    return checks


def run(quick: bool = False) -> dict[str, Any]:
    found = recordings()
    recorded: dict[str, Any] = {}
    for name, path in list(found.items())[: 2 if quick else None]:
        people: list[Demonstrator] = list(load_demonstrations(path))
        recorded[name] = motion(people, min(len(people), 3 if quick else 10), seed=0)
    seeds = (0,) if quick else (0, 1, 2)
    repetitions = 3 if quick else 7
    settings = Paper3DSettings()
    simulated = {
        f"variable_seed_{seed}": motion(
            demonstrations(
                settings.path, HumanSettings(kind="variable"), repetitions, np.random.default_rng([seed, 1])
            ),
            repetitions,
            seed,
        )
        for seed in seeds
    }
    return {
        "recorded": recorded,
        "simulated": simulated,
        "recordings": {n: str(p) for n, p in found.items()},
        "targets_met": _targets(recorded, simulated),
    }
