"""Per-repetition figures every simulation and the demo report."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from laif.common.alignment import to_reference
from laif.common.human import Demonstrator

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RepetitionReport:
    """One row of the per-repetition table (SI units; det P in m^(2D))."""

    rep: int
    mean_det_P: float
    max_det_P: float
    rms_error_m: float
    nees_mean: float
    sensor_rotation_rad: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def normalised_errors(estimate: FloatArray, covariance: FloatArray, truth: FloatArray) -> FloatArray:
    """``e^T P^-1 e`` per tick: estimate (N, D), covariance (N, D, D), truth (N, D) -> (N,)."""
    error = estimate - truth
    lower = np.linalg.cholesky(covariance)
    whitened = np.linalg.solve(lower, error[..., None])[..., 0]
    return np.einsum("nd,nd->n", whitened, whitened)


def repetition_report(
    rep: int, estimate: FloatArray, covariance: FloatArray, truth: FloatArray, sensor_rotation_rad: float
) -> RepetitionReport:
    """Figures of one repetition from its fused estimate (N, D), covariance (N, D, D) and ground truth (N, D)."""
    det = np.linalg.det(covariance)
    error = estimate - truth
    return RepetitionReport(
        rep=rep,
        mean_det_P=float(det.mean()),
        max_det_P=float(det.max()),
        rms_error_m=float(np.sqrt(np.mean(np.einsum("nd,nd->n", error, error)))),
        nees_mean=float(normalised_errors(estimate, covariance, truth).mean()),
        sensor_rotation_rad=float(sensor_rotation_rad),
    )


def format_table(rows: list[dict[str, object]], columns: list[str]) -> str:
    """A plain-text table of ``rows`` (dicts) with the given column order."""

    def cell(value: object) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    body = [[cell(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in body)) if body else len(c) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)) for r in body]
    return "\n".join(lines)


# -- demonstrations without a known phase: the skill against the mean of the demonstrations ----------------


@njit(cache=True)
def _dtw_cost(a: FloatArray, b: FloatArray) -> FloatArray:
    n, m = a.shape[0], b.shape[0]
    cost = np.full((n + 1, m + 1), np.inf)
    cost[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d = math.sqrt(
                (a[i - 1, 0] - b[j - 1, 0]) ** 2 + (a[i - 1, 1] - b[j - 1, 1]) ** 2 + (a[i - 1, 2] - b[j - 1, 2]) ** 2
            )
            cost[i, j] = d + min(cost[i - 1, j], cost[i, j - 1], cost[i - 1, j - 1])
    return cost


def dtw_matches(reference: FloatArray, path: FloatArray) -> FloatArray:
    """For each of the (n, 3) ``reference`` points, the mean of the (m, 3) ``path`` points dynamic time warping
    matches to it -> (n, 3) (both ends matched to each other, steps of one sample)."""
    reference, path = np.ascontiguousarray(reference, dtype=float), np.ascontiguousarray(path, dtype=float)
    cost = _dtw_cost(reference, path)
    i, j = reference.shape[0], path.shape[0]
    total, count = np.zeros_like(reference), np.zeros(reference.shape[0])
    while i > 0 and j > 0:
        total[i - 1] += path[j - 1]
        count[i - 1] += 1
        step = np.argmin([cost[i - 1, j - 1], cost[i - 1, j], cost[i, j - 1]])
        i, j = (i - 1, j - 1) if step == 0 else (i - 1, j) if step == 1 else (i, j - 1)
    return total / np.maximum(count, 1)[:, None]


def motion_end_s(demonstration: Demonstrator, radius_m: float, step_s: float = 0.002) -> float:
    """When a demonstration's motion ends: from when on its fingertip stays within ``radius_m`` of where it
    ends (s since its start signal)."""
    t = np.arange(0.0, demonstration.duration_s + step_s, step_s)
    position = demonstration.position(t)
    away = np.flatnonzero(np.linalg.norm(position - position[-1], axis=1) > radius_m)
    return float(t[away[-1] + 1]) if away.size and away[-1] + 1 < t.size else float(t[-1])


def demonstrated_paths(demonstrations: Sequence[Demonstrator], step_s: float) -> list[FloatArray]:
    """Each demonstration's fingertip over its motion (start to end, ``step_s`` apart) -> list of (m, 3)."""
    return [d.position(np.arange(0.0, d.duration_s + step_s / 2, step_s)) for d in demonstrations]


def skill_against_demonstrations(
    skill_m: FloatArray, demonstrations: Sequence[Demonstrator], step_s: float = 0.02
) -> tuple[float, float | None]:
    """The learned skill's path (n, 3) against the demonstrations so far, each aligned to it by dynamic time
    warping: (the RMS distance of the skill from their mean, the demonstrations' own RMS spread around that
    mean, unbiased; None for one demonstration) in metres."""
    return skill_against_paths(skill_m, demonstrated_paths(demonstrations, step_s))


def skill_against_paths(skill_m: FloatArray, paths: Sequence[FloatArray]) -> tuple[float, float | None]:
    """:func:`skill_against_demonstrations` of demonstrated paths (each (m, 3), in time order)."""
    matched = np.stack([dtw_matches(skill_m, path) for path in paths])
    mean = matched.mean(axis=0)
    error = float(np.sqrt(np.mean(np.sum((skill_m - mean) ** 2, axis=1))))
    if matched.shape[0] < 2:
        return error, None
    squared = np.sum((matched - mean) ** 2, axis=2).sum(axis=0) / (matched.shape[0] - 1)
    return error, float(np.sqrt(np.mean(squared)))


def aligned_spread_m(
    truths: Sequence[FloatArray], phase_maps: Sequence[FloatArray | None], reference_ticks: int, tick_s: float
) -> float | None:
    """The RMS spread of the true demonstrations around their mean, each placed on the reference time by the
    phase map the repetition was trained with (what the estimated spread estimates, without the camera's noise):
    ``truths`` per repetition (n_j, 3) on its own ticks, ``phase_maps`` (n_j,) (None: its own time); None for
    one repetition."""
    if len(truths) < 2:
        return None
    placed = []
    for truth, phase in zip(truths, phase_maps, strict=True):
        own = np.arange(truth.shape[0]) * tick_s if phase is None else np.asarray(phase, dtype=float)
        placed.append(to_reference(own, truth, reference_ticks, tick_s))
    stack = np.stack(placed)
    deviation = stack - stack.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(deviation**2, axis=2).sum(axis=0) / (len(truths) - 1))))
