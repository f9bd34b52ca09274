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

from laif.common.geometry import FloatArray

#: chi-square(3) at 0.999 (one observation against the rest) and at 0.99 (the fitted drift).
_CHI2_3 = 16.27
_CHI2_3_DRIFT = 11.34
#: Information added in every direction when fusing: a direction nothing measured (no depth) keeps 1 m.
_VAGUE = 1.0


def _beyond(deviation: FloatArray, radius_m: float) -> FloatArray:
    """Each deviation (..., 3) shortened by ``radius_m`` (zero within it)."""
    length = np.linalg.norm(deviation, axis=-1, keepdims=True)
    return deviation * np.clip(1.0 - radius_m / np.maximum(length, 1e-300), 0.0, None)


def _fused(points: FloatArray, information: FloatArray) -> FloatArray:
    """The point (3,) that (K, 3) points of (K, 3, 3) information fuse to."""
    total = information.sum(axis=0) + _VAGUE * np.eye(3)
    return np.linalg.solve(total, np.einsum("kij,kj->i", information, points))


def _drift(t_s: FloatArray, points: FloatArray, information: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The fitted motion over the stretch (3,) and its information (3, 3): ``p_k = c + v (t_k - mean t)``
    weighted by the information, ``drift = v (t_K - t_1)``."""
    tau = t_s - t_s.mean()
    span = float(t_s[-1] - t_s[0])
    # Normal equations of (c, v): [[sum L, sum tau L], [sum tau L, sum tau^2 L]].
    normal = np.zeros((6, 6))
    normal[:3, :3] = information.sum(axis=0) + _VAGUE * np.eye(3)
    normal[:3, 3:] = normal[3:, :3] = np.einsum("k,kij->ij", tau, information)
    normal[3:, 3:] = np.einsum("k,kij->ij", tau**2, information) + _VAGUE * span**2 * np.eye(3)
    right = np.concatenate([np.einsum("kij,kj->i", information, points),
                            np.einsum("k,kij,kj->i", tau, information, points)])
    solution = np.linalg.solve(normal, right)
    # The velocity's information is the Schur complement of the centre's block.
    velocity_information = normal[3:, 3:] - normal[3:, :3] @ np.linalg.solve(normal[:3, :3], normal[:3, 3:])
    return solution[3:] * span, velocity_information / max(span, 1e-9) ** 2


def is_rest(points: FloatArray, information: FloatArray, radius_m: float, t_s: FloatArray | None = None) -> bool:
    """Whether (K, 3) observations of (K, 3, 3) information at times ``t_s`` (K,; default evenly spaced) are of
    a fingertip at rest (module docstring)."""
    centre = _fused(points, information)
    beyond = _beyond(points - centre, radius_m)
    if np.max(np.einsum("ki,kij,kj->k", beyond, information, beyond)) > _CHI2_3:
        return False
    if len(points) < 4:
        return True
    times = np.arange(len(points), dtype=float) if t_s is None else np.asarray(t_s, dtype=float)
    drift, drift_information = _drift(times, points, information)
    moved = _beyond(drift, radius_m)
    return float(moved @ drift_information @ moved) <= _CHI2_3_DRIFT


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
