"""``laif bench gradients``: which gradient should steer the camera (issue 14 item 6).

paper3d with the active camera and the project's control law (``log det P``, its gain), the same seeds
and the same repetitions for each ``ViewpointSettings.gradient``:

- ``exact``: the exact SO(3) gradient of the objective with the point's camera-frame covariance held;
- ``full``: the exact gradient plus the motion of the point in the camera frame while the camera turns
  about the pivot (``Sigma_c`` follows the orbit);
- ``paper``: the form of eq. (11).

Reported per repetition (mean over the seeds): mean det P and the RMS error, for both experiments, and
the passive camera of the same seeds as the reference; plus the cost of one ``viewpoint_step`` with each
gradient, timed interleaved in the same run.

Rule for the best gradient (:func:`best_gradient`): among the gradients whose RMS error over repetitions
2.. (mean over seeds and repetitions) is within ``RMS_TOLERANCE`` of the lowest one in every experiment,
the lowest mean det P summed over repetitions 2.. and both experiments. Repetition 1 is left out of the
score: its Q is the uninformed, isotropic start prior. Gradients whose sum is within ``DET_TOLERANCE`` of
the best one's tie with it (``equivalent_gradients``): the default counts as the best if it is among them,
so that the choice does not flip on differences smaller than the spread between seeds.

``--quick`` (seed 0, 3 repetitions) is a smoke test, not the decision: ``paper`` has the lowest det P at
repetition 3 and a higher one from repetition 4 on, so the quick run tends to name it best.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any, get_args

import numpy as np

from laif.common.covariance import CovarianceSettings
from laif.common.geometry import look_at_rotation
from laif.common.reference import PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.viewpoint import StepGradient, ViewpointSettings, viewpoint_step
from laif.simulation.paper3d import EXPERIMENTS, Experiment, Paper3DSettings, simulate_paper3d

GRADIENTS: tuple[StepGradient, ...] = ("exact", "full", "paper")
assert set(GRADIENTS) == set(get_args(StepGradient))
SEEDS = (0, 1, 2)
REPETITIONS = 5
#: An RMS error this much above the best (relative) still counts as "not worse".
RMS_TOLERANCE = 0.05
#: A summed mean det P this much above the best (relative) ties with it.
DET_TOLERANCE = 0.05


def with_gradient(settings: Paper3DSettings, gradient: StepGradient) -> Paper3DSettings:
    return replace(settings, control=settings.control.model_copy(update={"gradient": gradient}))


def measure(
    seeds: Sequence[int],
    repetitions: int,
    experiments: Sequence[Experiment] = EXPERIMENTS,
    gradients: Sequence[StepGradient] = GRADIENTS,
    base: Paper3DSettings | None = None,
) -> dict[str, Any]:
    """Per repetition, mean over ``seeds``: ``mean_det_P_<experiment>_<case>``,
    ``rms_error_m_<experiment>_<case>`` and ``rotation_rad_<experiment>_<case>`` (``case`` a gradient or
    ``passive``), and the same per seed (a list per seed) under ``per_seed_<key>``."""
    base = base or Paper3DSettings.paper_assumptions()
    figures: dict[str, Any] = {}
    for experiment in experiments:
        cases: list[tuple[str, Paper3DSettings, bool]] = [
            (gradient, with_gradient(base, gradient), True) for gradient in gradients
        ]
        cases.append(("passive", base, False))
        for name, settings, active in cases:
            runs = [
                [r.report for r in simulate_paper3d(repetitions, experiment, settings, active, seed)] for seed in seeds
            ]
            for key, field in (
                ("mean_det_P", "mean_det_P"),
                ("rms_error_m", "rms_error_m"),
                ("rotation_rad", "sensor_rotation_rad"),
            ):
                values = [[getattr(r, field) for r in reports] for reports in runs]
                figures[f"{key}_{experiment}_{name}"] = np.mean(values, axis=0).tolist()
                figures[f"per_seed_{key}_{experiment}_{name}"] = values
    return figures


def scores(
    figures: Mapping[str, Sequence[float]], experiments: Sequence[str], gradients: Sequence[str]
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """Each gradient's mean det P summed over repetitions 2.. and the experiments, and its RMS error
    (mean over repetitions 2..) per experiment."""
    det = {g: float(sum(np.sum(figures[f"mean_det_P_{e}_{g}"][1:]) for e in experiments)) for g in gradients}
    rms = {e: {g: float(np.mean(figures[f"rms_error_m_{e}_{g}"][1:])) for g in gradients} for e in experiments}
    return det, rms


def best_gradient(
    figures: Mapping[str, Sequence[float]],
    experiments: Sequence[str] = EXPERIMENTS,
    gradients: Sequence[str] = GRADIENTS,
    rms_tolerance: float = RMS_TOLERANCE,
    det_tolerance: float = DET_TOLERANCE,
) -> tuple[str, list[str]]:
    """The lowest summed mean det P (repetitions 2..) among the gradients whose RMS error is within
    ``rms_tolerance`` of the lowest in every experiment, and the gradients of that set whose sum is within
    ``det_tolerance`` of the best one's (the best included; see the module docstring)."""
    det, rms = scores(figures, experiments, gradients)
    eligible = [
        g for g in gradients if all(rms[e][g] <= (1.0 + rms_tolerance) * min(rms[e].values()) for e in experiments)
    ]
    best = min(eligible, key=lambda g: det[g])
    return best, [g for g in eligible if det[g] <= (1.0 + det_tolerance) * det[best]]


def step_us(repeats: int, gradients: Sequence[StepGradient] = GRADIENTS) -> dict[str, list[float]]:
    """Wall time of single ``viewpoint_step`` calls (us) per gradient, interleaved so that load hits
    all alike; the tick of ``laif bench core`` (pinhole model, off-axis Q)."""
    pivot = np.asarray(PIVOT_M)
    position = pivot + np.array([-0.3, -0.2, 0.4])
    rotation = look_at_rotation(position, pivot)
    camera = CovarianceSettings()
    Q = np.diag([4e-4, 1e-4, 2.5e-3])
    point = pivot + np.array([0.05, -0.02, 0.01])
    controls = {g: ViewpointSettings(gradient=g) for g in gradients}
    timings: dict[str, list[float]] = {g: [] for g in gradients}
    for _ in range(repeats + 1):  # the first round warms up
        for g, control in controls.items():
            start = time.perf_counter()
            viewpoint_step(Q, rotation, position, pivot, camera, point, False, control, ZED2_HD720_PINHOLE)
            timings[g].append((time.perf_counter() - start) * 1e6)
    return {g: t[1:] for g, t in timings.items()}


def run(quick: bool = False) -> dict[str, Any]:
    seeds, repetitions = (SEEDS[:1], 3) if quick else (SEEDS, REPETITIONS)
    figures = measure(seeds, repetitions)
    det, rms = scores(figures, EXPERIMENTS, GRADIENTS)
    best, equivalent = best_gradient(figures)
    timings = step_us(300 if quick else 3000)
    result: dict[str, Any] = {
        **figures,
        **{f"mean_det_P_sum_rep2on_{g}": det[g] for g in GRADIENTS},
        **{f"rms_error_m_mean_rep2on_{e}_{g}": rms[e][g] for e in EXPERIMENTS for g in GRADIENTS},
        **{f"step_us_p50_{g}": float(np.percentile(t, 50)) for g, t in timings.items()},
        **{f"step_us_p99_{g}": float(np.percentile(t, 99)) for g, t in timings.items()},
        "best_gradient": best,
        "equivalent_gradients": equivalent,
        "default_gradient": ViewpointSettings().gradient,
        "paper_option_gradient": Paper3DSettings.paper().control.gradient,
        "rule": (
            f"lowest mean det P summed over repetitions 2-{repetitions} and both experiments, among the "
            f"gradients whose RMS error (mean over repetitions 2-{repetitions}) is within "
            f"{RMS_TOLERANCE:.0%} of the lowest in each experiment; within {DET_TOLERANCE:.0%} of that "
            f"sum is a tie, and a tie keeps the default"
        ),
        "seeds": list(seeds),
        "repetitions": repetitions,
    }
    result["targets_met"] = {
        "default_is_best": result["default_gradient"] in equivalent,
        "paper_option_uses_paper_gradient": result["paper_option_gradient"] == "paper",
    }
    return result
