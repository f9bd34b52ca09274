"""How much a person varies from one repetition to the next: the spread ``S`` around the mean motion ``mu``.

The model, at each phase ``tau`` of the reference time (SPEC section 7, "real
demonstrators")::

    x_j(tau) = mu(tau) + e_j(tau),   e_j ~ N(0, S(tau)),   j = 1 .. J,

repetition ``j``'s demonstration ``x_j`` is the skill's mean ``mu`` plus the
person's own deviation ``e_j``, independent between repetitions; the camera
sees ``x_j`` with its noise. Two uncertainties follow: that of the skill, the
posterior covariance ``M`` of ``mu``, which shrinks with every repetition, and
the person's spread ``S``, which does not. The next repetition's demonstration
is ``N(mu, M + S)``: the prior fusion weighs the camera against.

The skill's posterior (:func:`skill_posterior`) uses what each repetition saw
on a grid of phases, its data-only information ``Lambda_j = sum_k L_k`` and
``eta_j = sum_k L_k p_k`` (``L_k`` rank 2 where a depth was missing, 0 where
nothing was seen), with ``mu`` integrated exactly::

    Lambda_e = Lambda - Lambda (S^-1 + Lambda)^-1 Lambda     (= (S + Lambda^-1)^-1: a repetition's view of mu)
    b        = (I + Lambda S)^-1 eta                          (= Lambda_e y_j)
    M        = (M0^-1 + sum_j Lambda_e,j)^-1,   mu = M (M0^-1 mu0 + sum_j b_j)

The spread (:func:`estimate_spread`) comes from each repetition's own
observations, each once at its phase: an observation ``y`` of noise ``R`` of
repetition ``j``, against the skill learned from the other repetitions
(``mu_-j``, ``M_-j``: leave one out, so that ``y`` is independent of them),
has ``E[(y - mu_-j)(y - mu_-j)^T] = S + R + M_-j``: the difference is an
unbiased sample of ``S``. The samples are averaged along the phase (``S`` is
smooth, and a phase seen badly borrows from its neighbours), regularised for
few repetitions by ``prior_weight`` pseudo-repetitions of ``prior_spread_m^2
I``, and projected onto the matrices with every eigenvalue at least
``floor_m^2``; ``M_-j`` depends on ``S``, so this is iterated (damped) to its
fixed point. One repetition says nothing about the spread; each one more adds
about one sample per phase, hence :attr:`SpreadEstimate.dof`. (The
expectation-maximisation of ``S`` from the grid converges so slowly where the
spread is small against the camera's noise that it stops far above it, and
the grid's held observations carry their age as if it were spread.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from laif.common.alignment import interpolate_ticks
from laif.common.geometry import FloatArray

_EYE = np.eye(3)
#: A leave-one-out skill this uncertain (its largest variance, in prior spreads squared) at an observation's phase
#: says nothing of the spread there (the other repetitions did not see that point in full).
_UNINFORMATIVE = 25.0


@dataclass(frozen=True)
class PhaseObservations:
    """A repetition's own observations, each once, on the reference time (K of them).

    Attributes
    ----------
    phase_s : (K,) the reference time of each (its repetition's phase map at its capture).
    points_m : (K, 3) the observed world points; ``covariance_m2`` (K, 3, 3) their noise (SPD: observations
        with a depth).
    """

    phase_s: FloatArray
    points_m: FloatArray
    covariance_m2: FloatArray


@dataclass(frozen=True)
class SpreadEstimate:
    """The person's spread and the skill's mean, per phase (G grid points).

    Attributes
    ----------
    spread_m2 : (G, 3, 3) ``S``, SPD.
    mean_m : (G, 3) ``mu``, the posterior mean of the skill.
    mean_covariance_m2 : (G, 3, 3) ``M``, its posterior covariance (the skill's uncertainty).
    dof : (G,) how many repetitions' worth of evidence ``S`` rests on (``prior_weight`` plus the
        repetitions beyond the first that observed the phase): the relative standard error of a variance in
        ``S`` is about ``sqrt(2 / dof)``.
    """

    spread_m2: FloatArray
    mean_m: FloatArray
    mean_covariance_m2: FloatArray
    dof: FloatArray


def _symmetric(a: FloatArray) -> FloatArray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def smooth_along_phase(values: FloatArray, half_width: int) -> FloatArray:
    """The centred moving mean of ``values`` (G, ...) over ``2 half_width + 1`` grid points, cut at the ends
    (a convex combination: SPD matrices stay SPD)."""
    values = np.asarray(values, dtype=float)
    if half_width <= 0 or values.shape[0] < 2:
        return values.copy()
    g = values.shape[0]
    cumulative = np.concatenate([np.zeros((1,) + values.shape[1:]), np.cumsum(values, axis=0)])
    low = np.clip(np.arange(g) - half_width, 0, g)
    high = np.clip(np.arange(g) + half_width + 1, 0, g)
    count = (high - low).reshape((-1,) + (1,) * (values.ndim - 1))
    return (cumulative[high] - cumulative[low]) / count


def skill_posterior(
    information: FloatArray,
    information_vector: FloatArray,
    spread_m2: FloatArray,
    prior_mean_m: FloatArray,
    prior_covariance_m2: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """The skill's posterior ``N(mu, M)`` given J repetitions' data and the spread, per phase.

    Parameters
    ----------
    information : (J, G, 3, 3) each repetition's data-only information ``Lambda_j`` (PSD); J may be 0.
    information_vector : (J, G, 3) its ``eta_j``.
    spread_m2 : (G, 3, 3) ``S`` (SPD).
    prior_mean_m, prior_covariance_m2 : (G, 3), (G, 3, 3) the skill's prior (``M0`` SPD).

    Returns
    -------
    mean (G, 3) and covariance (G, 3, 3).
    """
    lam, eta = np.asarray(information, dtype=float), np.asarray(information_vector, dtype=float)
    S = np.asarray(spread_m2, dtype=float)
    prior_information = np.linalg.inv(prior_covariance_m2)
    total = prior_information.copy()
    vector = np.einsum("gij,gj->gi", prior_information, prior_mean_m)
    if lam.shape[0]:
        inner = np.linalg.inv(np.linalg.inv(S)[None] + lam)  # (S^-1 + Lambda)^-1, SPD for PSD Lambda
        total = total + _symmetric(lam - lam @ inner @ lam).sum(axis=0)
        vector = vector + np.linalg.solve(_EYE + lam @ S[None], eta[..., None])[..., 0].sum(axis=0)
    M = _symmetric(np.linalg.inv(total))
    return np.einsum("gij,gj->gi", M, vector), M


def _spread_samples(
    j: int,
    information: FloatArray,
    information_vector: FloatArray,
    observations: PhaseObservations,
    S: FloatArray,
    grid_s: float,
    prior_mean_m: FloatArray,
    prior_covariance_m2: FloatArray,
    uninformative_m2: float,
) -> tuple[FloatArray, FloatArray]:
    """Repetition ``j``'s samples of ``S`` against the others' skill, spread onto the grid (linear weights):
    their sum (G, 3, 3) and their weight (G,)."""
    others = np.arange(information.shape[0]) != j
    mean, M = skill_posterior(information[others], information_vector[others], S, prior_mean_m, prior_covariance_m2)
    position = observations.phase_s / grid_s
    deviation = observations.points_m - interpolate_ticks(mean, position)
    at = interpolate_ticks(M, position)
    samples = np.einsum("ki,kj->kij", deviation, deviation) - observations.covariance_m2 - at
    informative = np.linalg.eigvalsh(at)[:, -1] < uninformative_m2
    g = mean.shape[0]
    low = np.clip(np.floor(position).astype(int), 0, g - 1)
    high = np.minimum(low + 1, g - 1)
    fraction = np.clip(position - low, 0.0, 1.0) * informative
    keep = (1.0 - np.clip(position - low, 0.0, 1.0)) * informative
    total, weight = np.zeros((g, 3, 3)), np.zeros(g)
    np.add.at(total, low, keep[:, None, None] * samples)
    np.add.at(total, high, fraction[:, None, None] * samples)
    np.add.at(weight, low, keep)
    np.add.at(weight, high, fraction)
    return total, weight


def estimate_spread(
    information: FloatArray,
    information_vector: FloatArray,
    observations: Sequence[PhaseObservations],
    grid_s: float,
    prior_spread_m: float,
    prior_weight: float,
    smoothing_points: int,
    floor_m: float,
    prior_mean_m: FloatArray,
    prior_covariance_m2: FloatArray,
    iterations: int = 12,
) -> SpreadEstimate:
    """The spread ``S`` of J repetitions around their mean, per phase (see the module docstring), and the
    skill's posterior given it.

    Parameters
    ----------
    information : (J, G, 3, 3) each repetition's data-only information on the phase grid (``grid_s`` apart).
    information_vector : (J, G, 3) its information vector.
    observations : each repetition's own observations on the reference time.
    grid_s : the grid's step, reference seconds.
    prior_spread_m, prior_weight : the regularising prior, ``prior_weight`` repetitions of
        ``prior_spread_m^2 I``.
    smoothing_points : half-width, in grid points, of the moving mean along the phase.
    floor_m : the smallest std in any direction (keeps ``S`` SPD where nothing varies).
    prior_mean_m, prior_covariance_m2 : (G, 3), (G, 3, 3) the skill's prior (the first repetition's:
        a vague ``sigma0^2 I``).
    iterations : fixed-point iterations (each halves the distance to it at worst).
    """
    lam = np.asarray(information, dtype=float)
    eta = np.asarray(information_vector, dtype=float)
    if lam.ndim != 4 or lam.shape[2:] != (3, 3) or eta.shape != lam.shape[:3] or len(observations) != lam.shape[0]:
        raise ValueError(
            f"information must be (J, G, 3, 3), its vector (J, G, 3) and the observations J, got "
            f"{lam.shape}, {eta.shape} and {len(observations)}"
        )
    repetitions, g = lam.shape[:2]
    prior = prior_spread_m**2 * _EYE
    S = np.broadcast_to(prior, (g, 3, 3)).copy()
    presence = np.zeros(g)
    for _ in range(iterations if repetitions > 1 else 0):
        total, weight, presence = np.zeros((g, 3, 3)), np.zeros(g), np.zeros(g)
        for j in range(repetitions):
            samples, weights = _spread_samples(
                j,
                lam,
                eta,
                observations[j],
                S,
                grid_s,
                prior_mean_m,
                prior_covariance_m2,
                _UNINFORMATIVE * prior_spread_m**2,
            )
            total += smooth_along_phase(samples, smoothing_points)
            smoothed = smooth_along_phase(weights, smoothing_points)
            weight += smoothed
            presence += smoothed > 0.0
        mean_sample = total / np.maximum(weight, 1e-12)[:, None, None]
        # In repetitions: the prior's weight against the repetitions that sampled the phase.
        raw = (prior_weight * prior + presence[:, None, None] * mean_sample) / (prior_weight + presence)[:, None, None]
        values, vectors = np.linalg.eigh(_symmetric(raw))
        projected = np.einsum("gij,gj,gkj->gik", vectors, np.maximum(values, floor_m**2), vectors)
        S = 0.5 * (S + projected)  # damped: the samples' M_-j depends on S
    mean_m, M = skill_posterior(lam, eta, S, prior_mean_m, prior_covariance_m2)
    return SpreadEstimate(S, mean_m, M, prior_weight + np.maximum(presence - 1.0, 0.0))


def spread_rms_m(spread_m2: FloatArray) -> float:
    """The person's spread as one figure: the RMS distance of a repetition from the mean, ``sqrt(mean tr S)``."""
    return float(np.sqrt(np.mean(np.trace(np.asarray(spread_m2, dtype=float), axis1=-2, axis2=-1))))


def typical_size_m(covariance_m2: FloatArray) -> float:
    """How large (N, 3, 3) covariances typically are along the phase, the median of ``sqrt(tr)``: a few phases no
    repetition measured in full (``sigma0`` along a ray) do not make it."""
    return float(np.median(np.sqrt(np.trace(np.asarray(covariance_m2, dtype=float), axis1=-2, axis2=-1))))
