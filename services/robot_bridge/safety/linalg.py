"""The small linear algebra of the chain, compiled: a Cholesky factorisation and solve, the capped smallest
singular value, the singularity damping and the damped least squares that maps the twist to joint velocities."""

from __future__ import annotations

import math

import numpy as np

from laif.common.geometry import FloatArray
from laif.common.kernels import compiled


@compiled
def cholesky(matrix: FloatArray) -> tuple[FloatArray, bool]:
    """Lower Cholesky factor of a symmetric (n, n) matrix, and whether it is positive definite.

    A non-positive pivot ends the factorisation with ``False`` (the factor is
    then incomplete): that answers "is it positive definite?" exactly, which
    is what :func:`capped_smallest_singular_value` asks.
    """
    n = matrix.shape[0]
    lower = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            total = matrix[i, j]
            for k in range(j):
                total -= lower[i, k] * lower[j, k]
            if i == j:
                if not total > 0.0:  # also catches NaN
                    return lower, False
                lower[i, i] = math.sqrt(total)
            else:
                lower[i, j] = total / lower[j, j]
    return lower, True


@compiled
def cholesky_solve(lower: FloatArray, rhs: FloatArray) -> FloatArray:
    """``x`` with ``L L^T x = rhs`` for the lower factor ``L`` (n, n) of :func:`cholesky`."""
    n = rhs.size
    y = np.empty(n)
    for i in range(n):
        total = rhs[i]
        for k in range(i):
            total -= lower[i, k] * y[k]
        y[i] = total / lower[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        total = y[i]
        for k in range(i + 1, n):
            total -= lower[k, i] * x[k]
        x[i] = total / lower[i, i]
    return x


@compiled
def capped_smallest_singular_value(jacobian: FloatArray, cap: float) -> float:
    """``min(s_min(J), cap)``: the smallest singular value where it is below ``cap``, else ``cap``.

    That is all :func:`singularity_damping` needs (0 from the threshold up),
    and away from singularities it is one Cholesky test instead of a
    decomposition: ``J J^T - cap^2 I`` is positive definite exactly when
    ``s_min > cap``. Below, ``s_min^2`` is the smallest eigenvalue of ``J J^T``.

    Parameters
    ----------
    jacobian : (6, n) float64 array, n >= 6
    cap : float
        > 0.

    Returns
    -------
    float
        In [0, cap].
    """
    gram = jacobian @ jacobian.T
    if cholesky(gram - cap * cap * np.eye(gram.shape[0]))[1]:
        return cap
    return min(cap, math.sqrt(max(np.linalg.eigvalsh(gram)[0], 0.0)))


@compiled
def singularity_damping(smallest_singular_value: float, sigma_threshold: float, lambda_max: float) -> float:
    """Damping factor lambda^2 for :func:`damped_least_squares`.

    ``lambda^2 = (1 - (s_min / sigma_threshold)^2) lambda_max^2`` when the
    smallest singular value ``s_min`` of the Jacobian is below the threshold,
    else 0 (Nakamura & Hanafusa 1986, Chiaverini 1997): continuous in
    ``s_min``, and the IK is exact away from singularities.

    Parameters
    ----------
    smallest_singular_value : float
        ``s_min`` >= 0, or :func:`capped_smallest_singular_value` with the threshold as cap.
    sigma_threshold : float
        > 0, same units as the singular values.
    lambda_max : float
        lambda at ``s_min = 0``.

    Returns
    -------
    float
        lambda^2 in [0, lambda_max^2].
    """
    if smallest_singular_value >= sigma_threshold:
        return 0.0
    return (1.0 - (smallest_singular_value / sigma_threshold) ** 2) * lambda_max**2


@compiled
def damped_least_squares(jacobian: FloatArray, twist: FloatArray, damping_sq: float) -> FloatArray:
    """Joint velocities ``J^T (J J^T + lambda^2 I)^-1 twist``.

    Parameters
    ----------
    jacobian : (6, n) float64 array
    twist : (6,) float64 array
        ``[v; omega]`` in the Jacobian's convention.
    damping_sq : float
        lambda^2 (not lambda), e.g. from :func:`singularity_damping`. With 0 the
        result is the exact inverse, which needs a full-rank Jacobian.

    Returns
    -------
    (n,) array
        Joint velocities. Each singular direction ``s`` of the Jacobian gets
        the gain ``s / (s^2 + lambda^2)`` <= ``1 / (2 lambda)``. NaN if
        ``J J^T + lambda^2 I`` is not positive definite (a non-finite Jacobian),
        which :func:`clamp_joint_speed` turns into a stop.
    """
    lower, positive_definite = cholesky(jacobian @ jacobian.T + damping_sq * np.eye(jacobian.shape[0]))
    if not positive_definite:
        return np.full(jacobian.shape[1], np.nan)
    return jacobian.T @ cholesky_solve(lower, twist)
