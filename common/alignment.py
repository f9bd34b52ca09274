"""Between a repetition's own time and the model's reference time: the phase map and its inverse.

A repetition is fused on its own tick grid ``t_k = k dt``; the model lives on
the reference grid ``tau_j = j dt``. The phase map ``tau(t_k)`` (from
:mod:`laif.common.phase`) takes the model to the repetition (the prior of tick
``k`` is the model at ``tau(t_k)``), and its inverse takes the fused
repetition back to the reference grid for training. Both interpolate
linearly, so a covariance stays symmetric positive definite (a convex
combination of SPD matrices is SPD).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from laif.common.fusion import fuse_batch
from laif.common.geometry import FloatArray
from laif.common.phase import PhaseModel, smooth_phase


def interpolate_ticks(values: FloatArray, position: FloatArray) -> FloatArray:
    """``values`` (N, ...) on ticks 0..N-1, linearly interpolated at fractional ``position`` (n,), held beyond
    the ends -> (n, ...)."""
    values = np.asarray(values, dtype=float)
    position = np.asarray(position, dtype=float).reshape(-1)
    rows = np.ascontiguousarray(values.reshape(values.shape[0], -1))
    return _interpolate_rows(rows, position).reshape((position.size,) + values.shape[1:])


@njit(cache=True)
def _interpolate_rows(rows: FloatArray, position: FloatArray) -> FloatArray:  # pragma: no cover - compiled
    """``rows`` (N, d) at ``position`` (n,) -> (n, d); compiled because fusion calls it at every tick (a few
    rows each time, where numpy's per-call cost is the whole cost)."""
    last = rows.shape[0] - 1
    out = np.empty((position.size, rows.shape[1]))
    for r in range(position.size):
        at = min(max(position[r], 0.0), float(last))
        low = min(int(np.floor(at)), last)
        high = min(low + 1, last)
        weight = at - low
        for c in range(rows.shape[1]):
            out[r, c] = (1.0 - weight) * rows[low, c] + weight * rows[high, c]
    return out


def model_at_phase(
    x1: FloatArray, Q: FloatArray, phase_s: FloatArray, phase_std_s: FloatArray, tick_s: float
) -> tuple[FloatArray, FloatArray]:
    """The model at phase estimates: its prediction there and its covariance widened by the phase's spread.

    An uncertain phase (std ``sigma``) spreads the prediction along the path by ``sigma v``, ``v = dx1/dtau``,
    so to first order the prior is ``N(x1(tau), Q(tau) + sigma^2 v v^T)``.

    Parameters
    ----------
    x1 : (N, 3) the model's prediction on its reference ticks.
    Q : (N, 3, 3) its covariance there.
    phase_s : (n,) phase estimates (reference seconds; held beyond ``[0, (N - 1) tick_s]``).
    phase_std_s : (n,) their standard deviations.
    tick_s : the reference tick.

    Returns
    -------
    (n, 3) predictions and (n, 3, 3) covariances.
    """
    x1 = np.ascontiguousarray(x1, dtype=float)
    Q9 = np.ascontiguousarray(np.asarray(Q, dtype=float).reshape(-1, 9))
    where = np.asarray(phase_s, dtype=float).reshape(-1) / tick_s
    prediction, covariance = _model_at_phase(x1, Q9, where, np.asarray(phase_std_s, dtype=float).reshape(-1), tick_s)
    return prediction, covariance.reshape(-1, 3, 3)


@njit(cache=True)
def _model_at_phase(
    x1: FloatArray, Q9: FloatArray, where: FloatArray, std: FloatArray, tick_s: float
) -> tuple[FloatArray, FloatArray]:  # pragma: no cover - compiled
    prediction = _interpolate_rows(x1, where)
    velocity = (_interpolate_rows(x1, where + 0.5) - _interpolate_rows(x1, where - 0.5)) / tick_s
    covariance = _interpolate_rows(Q9, where)
    for r in range(where.size):
        variance = std[r] ** 2
        for i in range(3):
            for j in range(3):
                covariance[r, 3 * i + j] += variance * (velocity[r, i] * velocity[r, j])
    return prediction, covariance


def motion_over_age(
    path: FloatArray, phase_s: FloatArray, rate: FloatArray, age_s: FloatArray, valid: np.ndarray, tick_s: float
) -> FloatArray:
    """The motion along a model's path over each measurement's age, at the tick's phase and rate.

    Parameters
    ----------
    path : (N, 3) the model's path on its reference ticks.
    phase_s : (n,) each tick's phase (reference seconds); ``rate`` (n,) its rate (reference s per s).
    age_s : (n, K) each measurement's age at the tick (s).
    valid : (n, K) which measurements there are (zero motion elsewhere).
    tick_s : the reference tick.

    Returns
    -------
    (n, K, 3) ``path(phase) - path(phase - rate age)``, the earlier phase held in ``[0, (N - 1) tick_s]``.
    """
    return _motion_over_age(
        np.ascontiguousarray(path, dtype=float),
        np.asarray(phase_s, dtype=float),
        np.asarray(rate, dtype=float),
        np.asarray(age_s, dtype=float),
        np.asarray(valid, dtype=np.bool_),
        tick_s,
    )


@njit(cache=True)
def _motion_over_age(
    path: FloatArray, phase_s: FloatArray, rate: FloatArray, age_s: FloatArray, valid: np.ndarray, tick_s: float
) -> FloatArray:  # pragma: no cover - compiled
    n, k = age_s.shape
    end_s = (path.shape[0] - 1) * tick_s
    now = _interpolate_rows(path, phase_s / tick_s)
    then_s = np.empty(n * k)
    for r in range(n):
        for c in range(k):
            then_s[r * k + c] = min(max(phase_s[r] - rate[r] * age_s[r, c], 0.0), end_s) / tick_s
    then = _interpolate_rows(path, then_s)
    motion = np.zeros((n, k, 3))
    for r in range(n):
        for c in range(k):
            if valid[r, c]:
                for i in range(3):
                    motion[r, c, i] = now[r, i] - then[r * k + c, i]
    return motion


def phase_at_ticks(
    observation_t_s: FloatArray, observation_phase_s: FloatArray, ticks: int, tick_s: float
) -> FloatArray:
    """The phase map on a repetition's ticks from its value at the observations.

    Parameters
    ----------
    observation_t_s : (K,) increasing observation times since the start signal.
    observation_phase_s : (K,) non-decreasing phases (reference seconds) there.
    ticks : number of ticks of the repetition.
    tick_s : tick period.

    Returns
    -------
    (ticks,) phase at ``k tick_s``: linear between observations, continued at
    the last observed rate after the last one (never back, never past the
    last phase's trend), held at the first before the first observation.
    """
    t = np.arange(ticks) * tick_s
    times, phases = np.asarray(observation_t_s, dtype=float), np.asarray(observation_phase_s, dtype=float)
    if times.size == 0:
        return t.copy()
    mapped = np.interp(t, times, phases)
    if times.size >= 2 and times[-1] > times[-2]:
        rate = max((phases[-1] - phases[-2]) / (times[-1] - times[-2]), 0.0)
        after = t > times[-1]
        mapped[after] = phases[-1] + rate * (t[after] - times[-1])
    return mapped


def to_reference(tick_phase_s: FloatArray, values: FloatArray, reference_ticks: int, tick_s: float) -> FloatArray:
    """A repetition's per-tick ``values`` (n, ...) resampled on the reference grid -> (reference_ticks, ...).

    Reference tick ``j`` takes the repetition's value at the time where the
    non-decreasing phase map ``tick_phase_s`` (n,) reaches ``j tick_s`` (within
    a pause, its middle); reference times beyond the map's range take the
    value at its end.
    """
    phase = np.asarray(tick_phase_s, dtype=float)
    if np.any(np.diff(phase) < 0.0):
        raise ValueError("the phase map must be non-decreasing")
    return interpolate_ticks(values, reaching_ticks(phase, np.arange(reference_ticks) * tick_s))


def reaching_ticks(tick_phase_s: FloatArray, phase_s: FloatArray) -> FloatArray:
    """The fractional ticks (m,) where the non-decreasing map (n,) reaches each of ``phase_s`` (m,).

    Within a plateau (a pause) the middle of it; before the map's first
    value tick 0, after its last tick ``n - 1``.
    """
    phase, target = np.asarray(tick_phase_s, dtype=float), np.asarray(phase_s, dtype=float)
    first_at = np.searchsorted(phase, target, side="left")  # first tick with phase >= target
    last_at = np.searchsorted(phase, target, side="right") - 1  # last tick with phase <= target
    ticks = 0.5 * (first_at + last_at).astype(float)  # on a plateau, or exactly on a sample
    between = (last_at < first_at) & (last_at >= 0) & (first_at < phase.size)
    low, high = last_at[between], first_at[between]
    ticks[between] = low + (target[between] - phase[low]) / (phase[high] - phase[low])
    return np.clip(ticks, 0.0, phase.size - 1)


@dataclass(frozen=True)
class AlignedModel:
    """The model placed on a finished repetition's ticks by its smoothed phase map.

    Attributes
    ----------
    phase_s : (n,) the phase map: reference time at each tick.
    x1_m : (n, 3) the prior's mean at each tick.
    Q_m2 : (n, 3, 3) its covariance.
    """

    phase_s: FloatArray
    x1_m: FloatArray
    Q_m2: FloatArray


def aligned_model(
    model: PhaseModel,
    x1: FloatArray,
    Q: FloatArray,
    observation_t_s: FloatArray,
    points: FloatArray,
    information: FloatArray,
    ticks: int,
    tick_s: float,
) -> AlignedModel:
    """The model on a finished repetition's ticks, aligned by all of its observations (forward-backward).

    Between the first and the last observation the prior is the model over the smoothed phase posterior
    (moment-matched: an uncertain phase widens it along the path); outside, the model at the phase map.

    Parameters
    ----------
    model : the phase model of ``x1``, ``Q``.
    x1 : (N, 3) the model's prediction on its reference ticks; ``Q`` (N, 3, 3) its covariance.
    observation_t_s : (K,) non-decreasing observation times since the start signal.
    points : (K, 3) the observed positions; ``information`` (K, 3, 3) their information for the phase.
    ticks : the repetition's number of ticks; ``tick_s`` the tick.
    """
    t = np.arange(ticks) * tick_s
    times = np.asarray(observation_t_s, dtype=float)
    smoothed = smooth_phase(model, times, points, information)
    phase = phase_at_ticks(times, smoothed.phase_s, ticks, tick_s)
    mean, covariance = interpolate_ticks(x1, phase / tick_s), interpolate_ticks(Q, phase / tick_s)
    if times.size:
        inside = (t >= times[0]) & (t <= times[-1])
        at = np.interp(t[inside], times, np.arange(times.size))
        mean[inside] = interpolate_ticks(smoothed.prior_mean_m, at)
        covariance[inside] = interpolate_ticks(smoothed.prior_covariance_m2, at)
    return AlignedModel(phase, mean, covariance)


def repetition_duration_s(tick_phase_s: FloatArray, model_duration_s: float, tick_s: float) -> float:
    """How long a repetition took to go through the model: the time from 5 % to 95 % of its phase, scaled
    to the whole (the rests at the two ends have no phase to measure). A repetition whose phase never got
    through the model (the alignment lost it) keeps the model's duration."""
    low, high = reaching_ticks(tick_phase_s, np.array([0.05, 0.95]) * model_duration_s)
    if tick_phase_s[-1] < 0.95 * model_duration_s or high <= low:
        return model_duration_s
    return float((high - low) * tick_s / 0.9)


def resting_point(
    prior_m: FloatArray, prior_covariance_m2: FloatArray, points: FloatArray, information: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Where a hand at rest is: one point, the model's ``N(prior_m, prior_covariance_m2)`` there fused once
    with all of the (K, 3) observations of the rest and their (K, 3, 3) information (eq. 2 with K
    measurements: ``P = (Q^-1 + sum L_k)^-1``, ``x = P (Q^-1 x1 + sum L_k p_k)``). Fusing tick by tick and
    averaging instead would count the prior once per tick and each held frame many times. Returns (3,) and
    (3, 3)."""
    [point], [covariance] = fuse_batch(
        np.asarray(prior_m, dtype=float)[None],
        np.asarray(prior_covariance_m2, dtype=float)[None],
        np.asarray(points, dtype=float)[None],
        np.asarray(information, dtype=float)[None],
    )
    return point, covariance
