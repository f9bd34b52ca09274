"""Where a hand came to rest: the observations, at the end of a sequence, of one still fingertip.

A stretch of observations is a rest when the fingertip did not move beyond
``radius_m`` (its stillness) plus the camera's noise: every observation is
within that of the point they fuse to, and the fitted motion over the stretch
(a weighted least-squares line through the observations, with their
information as weights) is within that of none: a slow drift, which each
observation's noise hides, shows in the fit of all of them. A deviation counts
beyond ``radius_m`` only, weighed by the noise (Mahalanobis): within the radius
it is free, beyond it must be noise (at the 0.999 level for one observation,
0.99 for the drift, tested on every stretch from the end back).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from laif.common.geometry import FloatArray

#: chi-square(3) at 0.999 (one observation against the rest) and at 0.99 (the fitted drift).
_CHI2_3 = 16.27
_CHI2_3_DRIFT = 11.34
#: Information added in every direction when fusing: a direction nothing measured (no depth) keeps 1 m.
_VAGUE = 1.0


# Compiled: the end rules test the last seconds of observations at every observation of an aligned repetition.
_compiled = njit(cache=True)


@_compiled
def _beyond(deviation: FloatArray, radius_m: float) -> FloatArray:  # pragma: no cover - compiled
    """Each deviation (K, 3) shortened by ``radius_m`` (zero within it)."""
    out = np.zeros_like(deviation)
    for k in range(deviation.shape[0]):
        length = np.sqrt(deviation[k, 0] ** 2 + deviation[k, 1] ** 2 + deviation[k, 2] ** 2)
        scale = max(1.0 - radius_m / max(length, 1e-300), 0.0)
        for i in range(3):
            out[k, i] = deviation[k, i] * scale
    return out


@_compiled
def _squared_norm(vector: FloatArray, information: FloatArray) -> float:  # pragma: no cover - compiled
    """``v^T L v`` of a (3,) vector and (3, 3) information."""
    total = 0.0
    for i in range(3):
        for j in range(3):
            total += vector[i] * information[i, j] * vector[j]
    return total


@_compiled
def _weighted_sums(
    points: FloatArray, information: FloatArray, weight: FloatArray
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover - compiled
    """``sum_k w_k L_k`` (3, 3) and ``sum_k w_k L_k p_k`` (3,) of (K, 3) points, (K, 3, 3) information."""
    matrix, vector = np.zeros((3, 3)), np.zeros(3)
    for k in range(points.shape[0]):
        for i in range(3):
            for j in range(3):
                matrix[i, j] += weight[k] * information[k, i, j]
                vector[i] += weight[k] * information[k, i, j] * points[k, j]
    return matrix, vector


@_compiled
def _fused(points: FloatArray, information: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """The point (3,) that (K, 3) points of (K, 3, 3) information fuse to."""
    total, weighted = _weighted_sums(points, information, np.ones(points.shape[0]))
    return np.linalg.solve(total + _VAGUE * np.eye(3), weighted)


@_compiled
def _drift(
    t_s: FloatArray, points: FloatArray, information: FloatArray
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover - compiled
    """The fitted motion over the stretch (3,) and its information (3, 3): ``p_k = c + v (t_k - mean t)``
    weighted by the information, ``drift = v (t_K - t_1)``."""
    tau = t_s - t_s.mean()
    span = t_s[-1] - t_s[0]
    # Normal equations of (c, v): [[sum L, sum tau L], [sum tau L, sum tau^2 L]].
    centre, centre_right = _weighted_sums(points, information, np.ones(points.shape[0]))
    cross, velocity_right = _weighted_sums(points, information, tau)
    square, _ = _weighted_sums(points, information, tau**2)
    normal = np.zeros((6, 6))
    normal[:3, :3] = centre + _VAGUE * np.eye(3)
    normal[:3, 3:] = cross
    normal[3:, :3] = cross
    normal[3:, 3:] = square + _VAGUE * span**2 * np.eye(3)
    right = np.concatenate((centre_right, velocity_right))
    solution = np.linalg.solve(normal, right)
    # The velocity's information is the Schur complement of the centre's block.
    velocity_information = square + _VAGUE * span**2 * np.eye(3) - cross @ np.linalg.solve(normal[:3, :3], cross)
    return solution[3:] * span, velocity_information / max(span, 1e-9) ** 2


@_compiled
def _is_rest(
    points: FloatArray, information: FloatArray, radius_m: float, t_s: FloatArray
) -> bool:  # pragma: no cover - compiled
    beyond = _beyond(points - _fused(points, information), radius_m)
    for k in range(points.shape[0]):
        if _squared_norm(beyond[k], information[k]) > _CHI2_3:
            return False
    if points.shape[0] < 4:
        return True
    drift, drift_information = _drift(t_s, points, information)
    moved = _beyond(drift.reshape(1, 3), radius_m)[0]
    return _squared_norm(moved, drift_information) <= _CHI2_3_DRIFT


def is_rest(points: FloatArray, information: FloatArray, radius_m: float, t_s: FloatArray | None = None) -> bool:
    """Whether (K, 3) observations of (K, 3, 3) information at times ``t_s`` (K,; default evenly spaced) are of
    a fingertip at rest (module docstring)."""
    points = np.ascontiguousarray(points, dtype=float)
    times = np.arange(len(points), dtype=float) if t_s is None else np.asarray(t_s, dtype=float)
    return bool(
        _is_rest(points, np.ascontiguousarray(information, dtype=float), float(radius_m), np.ascontiguousarray(times))
    )


def trailing_rest(points: FloatArray, information: FloatArray, radius_m: float, t_s: FloatArray | None = None) -> int:
    """Where a hand that ended at rest came to rest: the index of the first of the (K,) observations (points
    (K, 3), information (K, 3, 3), at times ``t_s`` (K,), in time order) from which on they are a rest
    (:func:`is_rest`; the search back stops where two stretches in a row are not); K - 1 when only the last one
    is, 0 when all are."""
    times = np.arange(len(points), dtype=float) if t_s is None else np.asarray(t_s, dtype=float)
    first, failed = len(points) - 1, False
    for k in range(len(points) - 2, -1, -1):
        if is_rest(points[k:], information[k:], radius_m, times[k:]):
            first, failed = k, False
        elif failed:  # twice in a row: one stretch in a hundred fails by chance, and each longer one is tested
            break
        else:
            failed = True
    return max(first, 0)
