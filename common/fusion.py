"""Covariance-weighted fusion of the model prediction and the measurements (SPEC eqs. 2, 3).

In information form, with the model prediction ``x1`` of covariance ``Q``
and measurements ``p_k`` of information ``L_k`` (``= Sigma_k^-1``; rank
deficient when a depth is missing)::

    P^-1 = Q^-1 + sum_k L_k
    p*   = P (Q^-1 x1 + sum_k L_k p_k) = x1 + P sum_k L_k (p_k - x1)

The implementation never forms ``Q^-1``: with ``Q = C C^T`` (Cholesky)::

    P = C (I + C^T L C)^-1 C^T,   L = sum_k L_k

``I + C^T L C`` is SPD with eigenvalues >= 1, so its Cholesky factor always
exists (for PSD ``L``), and ``P = W^T W`` with ``W`` from a triangular solve
is symmetric PSD by construction. This works for a nearly singular ``Q``
(late repetitions) and for ``Q = 1e4 I`` (first repetition) alike.

Also here: the model-covariance rules (eq. 1 and the consistent variant of
SPEC section 7) and the ellipsoid-enclosure test of Theorem 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from laif.common.covariance import information_from_covariance
from laif.common.geometry import FloatArray

ModelCovarianceRule = Literal["paper", "consistent"]

#: 0.25 s of the 2 ms robot loop.
DEFAULT_RESIDUAL_WINDOW = 125
#: (1e-4 m)^2: keeps the fitted model covariance SPD where the residual vanishes.
DEFAULT_RESIDUAL_FLOOR = 1e-8


@dataclass(frozen=True)
class Observation:
    """One measurement of one tick: a point and its information matrix (D = 2 or 3).

    Attributes
    ----------
    point : (D,) measured position, world frame.
    information : (D, D) symmetric PSD information matrix (inverse covariance).
    """

    point: FloatArray
    information: FloatArray

    @classmethod
    def from_covariance(cls, point: FloatArray, covariance: FloatArray) -> Observation:
        """Observation from a (D,) point and its (D, D) SPD covariance."""
        return cls(np.asarray(point, dtype=float), information_from_covariance(covariance))


def _cholesky(matrices: FloatArray, name: str) -> FloatArray:
    try:
        return np.linalg.cholesky(matrices)
    except np.linalg.LinAlgError:
        eig_min = np.linalg.eigvalsh(matrices).min(axis=-1)
        ticks = np.flatnonzero(~(eig_min > 0.0))[:5].tolist()
        raise ValueError(f"{name} is not symmetric positive definite at ticks {ticks}") from None


def _lower_solve(lower: FloatArray, rhs: FloatArray) -> FloatArray:
    """``lower^-1 rhs`` by forward substitution, (N, D, D), (N, D, M) -> (N, D, M).

    NumPy has no batched triangular solve; the loop runs over the D rows only,
    each step vectorised over the batch (faster than a batched LU solve here).
    """
    out = np.empty_like(rhs)
    for i in range(lower.shape[-1]):
        acc = rhs[:, i, :] - np.einsum("nj,njm->nm", lower[:, i, :i], out[:, :i, :])
        out[:, i, :] = acc / lower[:, i, i, None]
    return out


def fuse_batch(
    x1: FloatArray,
    Q: FloatArray,
    points: FloatArray,
    information: FloatArray,
    valid: NDArray[np.bool_] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Fuse the prediction with K measurements per tick, vectorised over N ticks.

    Parameters
    ----------
    x1 : (N, D) model predictions.
    Q : (N, D, D) SPD model covariances.
    points : (N, K, D) measured positions (ignored, may be NaN, where not valid).
    information : (N, K, D, D) symmetric PSD information matrices (not
        checked for symmetry here: this is the hot path).
    valid : (N, K) bool, which measurements exist; default all.

    Returns
    -------
    p_star : (N, D) fused estimates; ``x1`` exactly where no measurement is valid.
    P : (N, D, D) fused covariances; ``Q`` exactly where no measurement is valid.
    """
    x1 = np.asarray(x1, dtype=float)
    Q = np.asarray(Q, dtype=float)
    points = np.asarray(points, dtype=float)
    information = np.asarray(information, dtype=float)
    if x1.ndim != 2:
        raise ValueError(f"x1 must have shape (N, D), got {x1.shape}")
    n, d = x1.shape
    if Q.shape != (n, d, d):
        raise ValueError(f"Q must have shape {(n, d, d)}, got {Q.shape}")
    if points.ndim != 3 or points.shape[0] != n or points.shape[2] != d:
        raise ValueError(f"points must have shape ({n}, K, {d}), got {points.shape}")
    k = points.shape[1]
    if information.shape != (n, k, d, d):
        raise ValueError(f"information must have shape {(n, k, d, d)}, got {information.shape}")
    mask = np.ones((n, k), dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if mask.shape != (n, k):
        raise ValueError(f"valid must have shape {(n, k)}, got {mask.shape}")
    info = np.where(mask[..., None, None], information, 0.0)
    innovation = np.where(mask[..., None], points - x1[:, None, :], 0.0)
    if not (np.isfinite(info).all() and np.isfinite(innovation).all()):
        raise ValueError("valid measurements must have finite points and information")
    info_sum = info.sum(axis=1)
    weighted = np.einsum("nkij,nkj->ni", info, innovation)

    chol_q = _cholesky(Q, "Q")
    chol_q_t = np.swapaxes(chol_q, -1, -2)
    inner = np.eye(d) + chol_q_t @ info_sum @ chol_q
    w = _lower_solve(_cholesky(inner, "Q^-1 + sum of the information (is the information PSD?)"), chol_q_t)
    P = np.swapaxes(w, -1, -2) @ w
    p_star = x1 + np.einsum("nij,nj->ni", P, weighted)

    seen = mask.any(axis=1)
    # Exact pass-through: C C^T would reproduce Q only up to rounding.
    return np.where(seen[:, None], p_star, x1), np.where(seen[:, None, None], P, Q)


def fuse(x1: FloatArray, Q: FloatArray, observations: Sequence[Observation] = ()) -> tuple[FloatArray, FloatArray]:
    """Fuse one tick: prediction ``x1`` (D,) of covariance ``Q`` (D, D) with any number of observations.

    Several simultaneous sensors add their information. With no observation
    the result is ``(x1, Q)``.

    Returns
    -------
    p_star : (D,) fused estimate.
    P : (D, D) fused covariance.
    """
    x1 = np.asarray(x1, dtype=float)
    if x1.ndim != 1:
        raise ValueError(f"x1 must have shape (D,), got {x1.shape}")
    d = x1.shape[0]
    for i, o in enumerate(observations):
        if np.shape(o.point) != (d,) or np.shape(o.information) != (d, d):
            raise ValueError(
                f"observation {i} has point {np.shape(o.point)} and information {np.shape(o.information)}; "
                f"expected ({d},) and ({d}, {d})"
            )
    points = np.array([o.point for o in observations], dtype=float).reshape(1, -1, d)
    info = np.array([o.information for o in observations], dtype=float).reshape(1, -1, d, d)
    p_star, P = fuse_batch(x1[None], np.asarray(Q, dtype=float)[None], points, info)
    return p_star[0], P[0]


def first_repetition_covariance(n_ticks: int, dim: int = 3, sigma0: float = 100.0) -> FloatArray:
    """Model covariance of the first repetition, ``sigma0^2 I`` at every tick, -> (n_ticks, dim, dim)."""
    if n_ticks < 1:
        raise ValueError(f"n_ticks must be >= 1, got {n_ticks!r}")
    if not (np.isfinite(sigma0) and sigma0 > 0.0):
        raise ValueError(f"sigma0 must be finite and > 0, got {sigma0!r}")
    return np.broadcast_to(sigma0**2 * np.eye(dim), (n_ticks, dim, dim)).copy()


def fit_residual_covariance(
    residual: FloatArray, window: int = DEFAULT_RESIDUAL_WINDOW, floor: float = DEFAULT_RESIDUAL_FLOOR
) -> FloatArray:
    """Model-fit covariance ``Q_fit(t)``: centred moving mean of ``r r^T`` plus ``floor * I``.

    The mean of the outer product (not a centred covariance) is used because
    a locally constant fit bias is an error the model carries too. Near the
    ends the window is truncated to the available ticks.

    Parameters
    ----------
    residual : (N, D) DMP rollout minus its training data.
    window : window length in ticks (>= 1).
    floor : variance added on the diagonal (> 0), in m^2.

    Returns
    -------
    (N, D, D) SPD matrices.
    """
    r = np.asarray(residual, dtype=float)
    if r.ndim != 2 or r.shape[0] < 1:
        raise ValueError(f"residual must have shape (N, D) with N >= 1, got {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError("residual must be finite")
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive number of ticks, got {window!r}")
    if not (np.isfinite(floor) and floor > 0.0):
        raise ValueError(f"floor must be finite and > 0, got {floor!r}")
    n, d = r.shape
    outer = r[:, :, None] * r[:, None, :]
    cumulative = np.concatenate([np.zeros((1, d, d)), np.cumsum(outer, axis=0)])
    start = np.arange(n) - int(window) // 2
    lo, hi = np.clip(start, 0, n), np.clip(start + int(window), 0, n)
    mean = (cumulative[hi] - cumulative[lo]) / (hi - lo)[:, None, None]
    # Cumulative-sum differences are symmetric only up to rounding.
    return 0.5 * (mean + np.swapaxes(mean, -1, -2)) + floor * np.eye(d)


def model_covariance(
    previous_P: FloatArray,
    rule: ModelCovarianceRule = "paper",
    residual: FloatArray | None = None,
    window: int = DEFAULT_RESIDUAL_WINDOW,
    floor: float = DEFAULT_RESIDUAL_FLOOR,
) -> FloatArray:
    """Model covariance of repetition i from the fused covariance of repetition i-1.

    Parameters
    ----------
    previous_P : (N, D, D) ``(i-1)P(t)``.
    rule : ``"paper"`` (eq. 1, ``iQ = (i-1)P``) or ``"consistent"``
        (``iQ = (i-1)P + Q_fit``, Q_fit from :func:`fit_residual_covariance`).
    residual : (N, D) DMP fit residual; required by ``"consistent"``.
    window, floor : see :func:`fit_residual_covariance`.

    Returns
    -------
    (N, D, D) model covariances.
    """
    P = np.asarray(previous_P, dtype=float)
    if P.ndim != 3 or P.shape[1] != P.shape[2]:
        raise ValueError(f"previous_P must have shape (N, D, D), got {P.shape}")
    if rule == "paper":
        return P.copy()
    if rule != "consistent":
        raise ValueError(f"rule must be 'paper' or 'consistent', got {rule!r}")
    if residual is None:
        raise ValueError("rule 'consistent' needs the DMP fit residual")
    r = np.asarray(residual, dtype=float)
    if r.shape != P.shape[:2]:
        raise ValueError(f"residual must have shape {P.shape[:2]} (one row per tick of previous_P), got {r.shape}")
    return P + fit_residual_covariance(r, window, floor)


def ellipsoid_enclosed(inner: FloatArray, outer: FloatArray, rtol: float = 1e-9) -> NDArray[np.bool_]:
    """Whether ``S(inner)`` lies inside ``S(outer)`` in every direction (Lemma 1).

    ``S(A) = {y : y^T A^-1 y = 1}``; ``S(A)`` is enclosed by ``S(B)`` iff
    ``B - A`` is positive semidefinite. The smallest eigenvalue of ``B - A``
    may be negative by ``rtol`` times the largest eigenvalue magnitude of
    ``A`` and ``B`` (rounding).

    Parameters
    ----------
    inner, outer : (..., D, D) symmetric matrices.

    Returns
    -------
    (...,) bool.
    """
    a, b = np.asarray(inner, dtype=float), np.asarray(outer, dtype=float)
    scale = np.maximum(np.abs(np.linalg.eigvalsh(a)).max(axis=-1), np.abs(np.linalg.eigvalsh(b)).max(axis=-1))
    return np.linalg.eigvalsh(b - a).min(axis=-1) >= -rtol * scale
