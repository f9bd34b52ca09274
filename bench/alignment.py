"""``laif bench alignment``: the method's figures for a person who does not repeat at the same pace.

paper3d with the active camera, over a fixed set of seeds, all figures from the same run: the same
person (pace 1), a variable one (repetitions 2-5 at pace 0.7, 1.3, 0.7, 1.3, starting 0.3 s early,
0.8 s late, 0.3 s late and on time, each with a time warp of 30 %), with and without alignment; the
learned goal after the slow repetitions; NEES when the simulated camera draws from the noise model
that fusion assumes (the same person, aligned, and on the clock for comparison); how often Theorem 1
part 1 holds on the phase grid under both model rules; and the cost of one live phase update.
"""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np

from laif.common.human import Demonstrator, scheduled_repetitions
from laif.common.phase import PhaseFilter, PhaseModel, PhaseSettings
from laif.common.scene import TablePath
from laif.simulation.paper3d import Paper3DRepetition, Paper3DSettings, simulate_paper3d

#: Repetitions 2-5 of the variable person: (pace factor, start delay s).
VARIABLE_TIMING = ((0.7, -0.3), (1.3, 0.8), (0.7, 0.3), (1.3, 0.0))
WARP_FRACTION = 0.3
SEEDS = (0, 1, 2)


def matched(settings: Paper3DSettings) -> Paper3DSettings:
    """The simulated camera draws from the noise model that fusion assumes (:meth:`Paper3DSettings.matched_noise`)."""
    return settings.matched_noise()


def theorem1_fraction(runs: list[Paper3DRepetition]) -> float:
    """Share of reference ticks, over repetitions 2 on, where ``det P_i <= det P_{i-1}``."""
    held = [
        np.linalg.det(b.P_reference) <= np.linalg.det(a.P_reference) * (1 + 1e-9)
        for a, b in zip(runs, runs[1:], strict=False)
    ]
    return float(np.mean(np.concatenate(held))) if held else float("nan")


def phase_update_us(repeats: int) -> tuple[list[float], list[float]]:
    """Cost of each live phase update (predict 72 ms + one observation) over a repetition, us: wall time
    (what the target is on; on a shared machine it includes other processes' time) and this thread's CPU
    time. The garbage collector is off while timing, as in :mod:`timeit`: its pauses belong to the whole
    process's allocations, not to the update."""
    path, tick = TablePath(), 0.002
    t = np.arange(0.0, path.duration_s + tick / 2, tick)
    model = PhaseModel.from_model(path.position(t), np.tile(np.eye(3) * 1e-6, (t.size, 1, 1)), tick, PhaseSettings())
    rng = np.random.default_rng(0)
    PhaseFilter(model).observe(0.0, path.position(np.zeros(1))[0], np.eye(3))  # load the compiled kernel
    wall, cpu = [], []
    collecting = gc.isenabled()
    gc.disable()
    try:
        _time_updates(model, path, rng, repeats, wall, cpu)
    finally:
        if collecting:
            gc.enable()
    return wall, cpu


def _time_updates(
    model: PhaseModel, path: TablePath, rng: np.random.Generator, repeats: int, wall: list[float], cpu: list[float]
) -> None:
    for _ in range(repeats):
        live = PhaseFilter(model)
        for stamp in np.arange(0.0, path.duration_s, 0.072):
            point = path.position(np.array([stamp]))[0] + rng.normal(scale=0.005, size=3)
            information = np.eye(3) / 0.005**2
            start, start_cpu = time.perf_counter_ns(), time.thread_time_ns()
            live.observe(float(stamp), point, information)
            cpu.append((time.thread_time_ns() - start_cpu) / 1e3)
            wall.append((time.perf_counter_ns() - start) / 1e3)


def run(quick: bool = False) -> dict[str, Any]:
    seeds, repetitions = (SEEDS[:1], 3) if quick else (SEEDS, 5)
    aligned = Paper3DSettings()
    base = aligned.with_repetition(align=False)
    figures: dict[str, list[list[float]]] = {
        name: []
        for name in (
            "rms_error_m_same_pace",
            "rms_error_m_same_pace_no_align",
            "rms_error_m_variable",
            "rms_error_m_variable_no_align",
            "nees_mean_matched",
            "nees_mean_matched_no_align",
        )
    }
    goal_errors: list[float] = []
    theorem: dict[str, list[float]] = {"consistent": [], "paper": []}
    for seed in seeds:
        people = scheduled_repetitions(base.path, VARIABLE_TIMING, WARP_FRACTION, np.random.default_rng([seed, 2]))

        # seed and people bound now: errors() runs within this iteration only.
        def errors(
            settings: Paper3DSettings, variable: bool, seed: int = seed, people: list[Demonstrator] = people
        ) -> list[Paper3DRepetition]:
            return simulate_paper3d(repetitions, "no_occlusion", settings, True, seed, people if variable else None)

        figures["rms_error_m_same_pace"].append([r.report.rms_error_m for r in errors(aligned, False)])
        figures["rms_error_m_same_pace_no_align"].append([r.report.rms_error_m for r in errors(base, False)])
        variable = errors(aligned, True)
        figures["rms_error_m_variable"].append([r.report.rms_error_m for r in variable])
        figures["rms_error_m_variable_no_align"].append([r.report.rms_error_m for r in errors(base, True)])
        slow = [i for i, (pace, _) in enumerate(VARIABLE_TIMING[: repetitions - 1], start=1) if pace < 1.0]
        goal_errors.append(max(variable[i].goal_error_m for i in slow))
        figures["nees_mean_matched"].append([r.report.nees_mean for r in errors(matched(aligned), False)])
        figures["nees_mean_matched_no_align"].append([r.report.nees_mean for r in errors(matched(base), False)])
        theorem["consistent"].append(theorem1_fraction(variable))
        paper_rule = aligned.with_repetition(model=aligned.repetition.model.model_copy(update={"rule": "paper"}))
        theorem["paper"].append(theorem1_fraction(errors(paper_rule, True)))
    per_rep = {name: np.mean(values, axis=0).tolist() for name, values in figures.items()}
    same, varied, unaligned = (
        np.array(per_rep[name][1:])
        for name in ("rms_error_m_same_pace", "rms_error_m_variable", "rms_error_m_variable_no_align")
    )
    timings, cpu_timings = phase_update_us(1 if quick else 5)
    result: dict[str, Any] = {
        **per_rep,
        "goal_error_m": float(max(goal_errors)),
        "theorem1_fraction_consistent": float(np.mean(theorem["consistent"])),
        "theorem1_fraction_paper": float(np.mean(theorem["paper"])),
        "phase_estimate_us_p50": float(np.percentile(timings, 50)),
        "phase_estimate_us_p99": float(np.percentile(timings, 99)),
        "phase_estimate_cpu_us_p50": float(np.percentile(cpu_timings, 50)),
        "phase_estimate_cpu_us_p99": float(np.percentile(cpu_timings, 99)),
        "variable_over_same_pace_max": float(np.max(varied / same)),
        "no_align_over_variable_min": float(np.min(unaligned / varied)),
        "seeds": list(seeds),
        "repetitions": repetitions,
    }
    nees = np.array(per_rep["nees_mean_matched"])
    result["targets_met"] = {
        "variable_within_1.5x_same_pace": result["variable_over_same_pace_max"] <= 1.5,
        "alignment_3x_better": result["no_align_over_variable_min"] >= 3.0,
        "goal_error_le_5mm": result["goal_error_m"] <= 0.005,
        "nees_matched_1_to_6": bool(np.all((nees >= 1.0) & (nees <= 6.0))),
        "phase_estimate_p99_le_100us": result["phase_estimate_us_p99"] <= 100.0,
    }
    return result
