"""Step 6 of the chain, compiled: the workspace limit of the joint velocity actually sent, which looks ahead
over a stall of the loop (the camera's curved path at that joint velocity, then braking) and removes only the
camera velocity component that would cross the tolerance band of :mod:`laif.common.workspace`."""

from __future__ import annotations

import math

import numpy as np

from laif.common.geometry import FloatArray
from laif.common.kernels import compiled
from laif.common.workspace import WORKSPACE_TOLERANCE_M, Limited, camera_region, rate_bounds, stall_speed
from laif.services.robot_bridge.safety.linalg import cholesky, cholesky_solve

#: Order of the Taylor expansion of the camera path over a stall in
#: :func:`camera_path_derivatives`; the rest is bounded (:func:`_path_drift`).
#: At up to 1 rad/s per joint the camera path of a 0.1 s stall leaves the
#: straight line ``J_v qdot t`` by up to 16 mm; 2 mm are left after the
#: second order, 0.015 mm after the fourth (bounded by 0.02 mm typically,
#: 0.6 mm at the worst of 3000 random configurations and velocities).
PATH_ORDER = 4
_BINOMIAL = np.array(
    [
        [1.0, 0.0, 0.0, 0.0, 0.0],
        [1.0, 1.0, 0.0, 0.0, 0.0],
        [1.0, 2.0, 1.0, 0.0, 0.0],
        [1.0, 3.0, 3.0, 1.0, 0.0],
        [1.0, 4.0, 6.0, 4.0, 1.0],
    ]
)
_FACTORIAL = np.array([1.0, 1.0, 2.0, 6.0, 24.0, 120.0])
#: Rounds of the correction of :func:`workspace_limit_joint_velocity`: each one changes the path's curvature
#: a little, so the next one meets the new bound (two suffice but near singularities and at very fast joints,
#: where the motion is slowed as well).
PROJECTION_ITERATIONS = 4
#: The corrected outward speed aims this far below its bound, m/s, so rounding cannot leave it just above.
PROJECTION_MARGIN_M_S = 1e-9
#: How often :func:`workspace_limit_joint_velocity` halves the motion in search of one it can correct
#: (down to 1/4096), then bisects between the last two factors.
SLOWDOWN_HALVINGS = 12
SLOWDOWN_BISECTIONS = 4
#: Damping floor of the correction's least squares: joints at a position limit take no part in it, which can
#: leave the remaining Jacobian rank-deficient (lambda^2, in the Jacobian's units squared).
PROJECTION_DAMPING_SQ = 1e-9


@compiled
def camera_path_derivatives(jacobian: FloatArray, qdot: FloatArray) -> FloatArray:
    """Time derivatives of the camera position along ``q + qdot t`` at ``t = 0``, orders 1 to :data:`PATH_ORDER`.

    The path of a stall: the arm goes on at constant joint velocity, and the
    camera moves on a curve, not along ``J_v qdot`` (every joint turns the
    camera about its axis). Only the Jacobian is needed: with the product of
    exponentials from the current configuration, joint ``i`` acts on the
    camera point as ``qdot_i J_v,i`` and on a vector as ``qdot_i omega_i x``
    (``omega_i`` its axis, the angular column), so by Leibniz' rule, from the
    last joint to the first, ``D_k <- D_k + sum_m C(k, m) (qdot_i omega_i x)^m D_(k-m)``
    with ``(qdot_i omega_i x)^(k-1) qdot_i J_v,i`` for ``m = k``.

    Parameters
    ----------
    jacobian : (6, n) float64 array
        World-aligned camera Jacobian ``[J_v; J_omega]`` of revolute joints.
    qdot : (n,) float64 array
        Joint velocity, rad/s.

    Returns
    -------
    (PATH_ORDER, 3) array
        Row ``k - 1`` is the ``k``-th derivative, m/s^k (row 0 is ``J_v qdot``).
    """
    order = PATH_ORDER
    derivatives = np.zeros((order, 3))
    # powers[j, m] = (qdot_i omega_i x)^m of source j: the joint's own J_v,i qdot_i (j = 0, m < order), then
    # the old D_j (m <= order - j).
    powers = np.zeros((order, order, 3))
    for i in range(qdot.size - 1, -1, -1):
        w0, w1, w2 = jacobian[3, i] * qdot[i], jacobian[4, i] * qdot[i], jacobian[5, i] * qdot[i]
        for axis in range(3):
            powers[0, 0, axis] = jacobian[axis, i] * qdot[i]
            for j in range(1, order):
                powers[j, 0, axis] = derivatives[j - 1, axis]
        for j in range(order):
            for m in range(1, order - j if j == 0 else order - j + 1):
                x0, x1, x2 = powers[j, m - 1, 0], powers[j, m - 1, 1], powers[j, m - 1, 2]
                powers[j, m, 0] = w1 * x2 - w2 * x1
                powers[j, m, 1] = w2 * x0 - w0 * x2
                powers[j, m, 2] = w0 * x1 - w1 * x0
        for k in range(1, order + 1):
            for axis in range(3):
                total = powers[0, k - 1, axis]
                for m in range(1, k):
                    total += _BINOMIAL[k, m] * powers[k - m, m, axis]
                derivatives[k - 1, axis] += total
    return derivatives


@compiled
def _spin_and_reach(jacobian: FloatArray, qdot: FloatArray) -> tuple[float, float]:
    """``s = sum |qdot_i| |omega_i|``, rad/s, and ``rho = max |J_v,i|``, m (the camera's farthest joint axis)."""
    spin = 0.0
    reach = 0.0
    for i in range(qdot.size):
        spin += abs(qdot[i]) * math.sqrt(jacobian[3, i] ** 2 + jacobian[4, i] ** 2 + jacobian[5, i] ** 2)
        reach = max(reach, math.sqrt(jacobian[0, i] ** 2 + jacobian[1, i] ** 2 + jacobian[2, i] ** 2))
    return spin, reach


@compiled
def _path_drift(jacobian: FloatArray, qdot: FloatArray, horizon: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Camera velocity and bounds on the drift of a stall beyond the straight line ``J_v qdot t``.

    Returns the velocity (3,), then for the faces ``[lower x, y, z, upper x, y, z]``
    bounds (6,) on the outward displacement at ``horizon`` beyond the
    straight line, and (6,) on the outward velocity then beyond ``J_v qdot``.
    Both are sums of the outward parts of the Taylor terms of orders 2 to
    :data:`PATH_ORDER` (so they only grow with time and with a uniform scale
    of ``qdot``) and of a bound of the rest: each derivative of order ``k``
    is at most ``s^k rho`` with ``s = sum |qdot_i| |omega_i|`` and ``rho``
    the largest distance of the camera to a joint axis, which a stall of
    ``t`` grows by at most ``exp(s t)``.
    """
    derivatives = camera_path_derivatives(jacobian, qdot)
    spin, reach = _spin_and_reach(jacobian, qdot)
    order = PATH_ORDER
    rest = reach * spin ** (order + 1) * math.exp(spin * horizon)
    drift = np.full(6, rest * horizon ** (order + 1) / _FACTORIAL[order + 1])
    drift_rate = np.full(6, rest * horizon**order / _FACTORIAL[order])
    for k in range(2, order + 1):
        for axis in range(3):
            for face, outward in ((axis, -derivatives[k - 1, axis]), (axis + 3, derivatives[k - 1, axis])):
                if outward > 0.0:
                    drift[face] += outward * horizon**k / _FACTORIAL[k]
                    drift_rate[face] += outward * horizon ** (k - 1) / _FACTORIAL[k - 1]
    return derivatives[0].copy(), drift, drift_rate


@compiled
def outward_speed_limit(budget: float, drift: float, drift_rate: float, horizon: float, brake: float) -> float:
    """Largest outward speed ``w`` at which a stall, then braking, stays within ``budget``.

    The outward displacement of a stall of up to ``horizon`` is at most
    ``max(0, w horizon + drift)`` and the outward speed at its end at most
    ``w + drift_rate``, from which braking at ``brake`` adds its square over
    ``2 brake``. The limit is negative (a speed back inside) when the drift
    of the curved path alone would use up the budget.

    Parameters
    ----------
    budget : float
        Distance to the far side of the tolerance band, m, >= 0.
    drift, drift_rate : float
        Bounds from :func:`_path_drift`, m and m/s, >= 0.
    horizon : float
        Longest stall, s, > 0.
    brake : float
        Deceleration, m/s^2, > 0.

    Returns
    -------
    float
        m/s (positive: outwards).
    """
    # With u = w + drift_rate the stall term is u horizon + (drift - drift_rate horizon).
    excess = budget - drift + drift_rate * horizon
    if excess >= 0.0:
        speed = stall_speed(excess, horizon, brake) - drift_rate
    else:
        speed = excess / horizon - drift_rate
    if speed * horizon + drift >= 0.0:
        return speed
    # Moving inwards so fast that the stall ends inside: only the braking from the end speed counts. The min
    # keeps the stall inside where rounding put the first answer just on the wrong side of that case.
    return min(-drift / horizon, math.sqrt(2.0 * brake * budget) - drift_rate)


@compiled
def _stall_bounds(
    position: FloatArray,
    jacobian: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    horizon: float,
    brake: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Camera velocity ``J_v qdot`` (3,) and the interval ``[lo, hi]`` (3,), (3,) it must lie in.

    Without a stall the camera must stop on the face (the bounds of
    :func:`workspace_limit_twist`, no further out on or beyond it); a stall
    may take it into the tolerance band, never through it.
    """
    nominal_lo, nominal_hi = rate_bounds(position, lower, upper, dt, brake)
    # Most cycles are far from every face: the crude bound of the drift, |p''| <= rho s^2 exp(s t), settles them
    # without the Taylor terms.
    velocity = np.ascontiguousarray(jacobian[:3]) @ qdot
    spin, reach = _spin_and_reach(jacobian, qdot)
    growth = reach * spin * spin * math.exp(spin * horizon)
    crude = np.full(6, 0.5 * growth * horizon * horizon)
    crude_rate = np.full(6, growth * horizon)
    lo, hi = _bounds_with_drift(position, lower, upper, nominal_lo, nominal_hi, crude, crude_rate, horizon, brake)
    if np.all((velocity >= lo) & (velocity <= hi)):
        return velocity, lo, hi
    velocity, drift, drift_rate = _path_drift(jacobian, qdot, horizon)
    lo, hi = _bounds_with_drift(position, lower, upper, nominal_lo, nominal_hi, drift, drift_rate, horizon, brake)
    return velocity, lo, hi


@compiled
def _bounds_with_drift(
    position: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    nominal_lo: FloatArray,
    nominal_hi: FloatArray,
    drift: FloatArray,
    drift_rate: FloatArray,
    horizon: float,
    brake: float,
) -> tuple[FloatArray, FloatArray]:
    """The nominal bounds (3,), (3,) tightened by :func:`outward_speed_limit` of each face with its drift (6,)."""
    lo = nominal_lo.copy()
    hi = nominal_hi.copy()
    for axis in range(3):
        # Beyond the band the budget is 0: no further out, and workspace_limit_twist brings it back.
        budget_down = max(position[axis] - lower[axis] + WORKSPACE_TOLERANCE_M, 0.0)
        budget_up = max(upper[axis] - position[axis] + WORKSPACE_TOLERANCE_M, 0.0)
        lo[axis] = max(lo[axis], -outward_speed_limit(budget_down, drift[axis], drift_rate[axis], horizon, brake))
        hi[axis] = min(hi[axis], outward_speed_limit(budget_up, drift[axis + 3], drift_rate[axis + 3], horizon, brake))
    return lo, hi


@compiled
def _within_stall_bounds(
    position: FloatArray,
    jacobian: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    horizon: float,
    brake: float,
) -> bool:
    velocity, lo, hi = _stall_bounds(position, jacobian, qdot, dt, lower, upper, horizon, brake)
    return bool(np.all((velocity >= lo) & (velocity <= hi)))


@compiled
def _weighted_least_squares(
    jacobian: FloatArray, twist: FloatArray, weights: FloatArray, damping_sq: float
) -> FloatArray:
    """``W J^T (J W J^T + lambda^2 I)^-1 twist`` (n,): :func:`damped_least_squares` moving only joints with weight."""
    weighted = jacobian * weights
    lower, positive_definite = cholesky(weighted @ jacobian.T + damping_sq * np.eye(jacobian.shape[0]))
    if not positive_definite:
        return np.full(jacobian.shape[1], np.nan)
    return weighted.T @ cholesky_solve(lower, twist)


@compiled
def _row_correction(jacobian: FloatArray, change: FloatArray, weights: FloatArray) -> FloatArray:
    """Smallest weighted ``dq`` (n,) with ``J_v,a dq = change_a`` on the axes ``a`` where ``change`` (3,) is nonzero.

    Exact for the linear velocity at any damping, so a correction that the
    damped least squares left short (near a singularity) ends on its bound;
    the other components of the camera twist change as little as the joint
    norm allows. Zero if those rows are dependent (a position singularity).
    """
    axes = np.flatnonzero(change[:3])
    rows = np.empty((axes.size, jacobian.shape[1]))
    for r in range(axes.size):
        rows[r] = jacobian[axes[r]]
    weighted = rows * weights
    lower, positive_definite = cholesky(weighted @ rows.T)
    if not positive_definite:
        return np.zeros(jacobian.shape[1])
    return weighted.T @ cholesky_solve(lower, change[axes])


@compiled
def _project_outward(
    position: FloatArray,
    jacobian: FloatArray,
    qdot: FloatArray,
    dt: float,
    lower: FloatArray,
    upper: FloatArray,
    horizon: float,
    brake: float,
    movable: FloatArray,
    damping_sq: float,
) -> tuple[FloatArray, bool]:
    """Bring the camera velocity components over their :func:`_stall_bounds` to them; and whether that succeeded.

    Each correction is the damped least squares of the change of those
    components alone (the rest of the camera twist is kept), completed by
    :func:`_row_correction` where the damping left it short. It changes the
    curvature of the stall path and so the bounds, hence a few rounds.
    """
    corrected = qdot.copy()
    for _ in range(PROJECTION_ITERATIONS):
        velocity, lo, hi = _stall_bounds(position, jacobian, corrected, dt, lower, upper, horizon, brake)
        change = np.zeros(jacobian.shape[0])
        for axis in range(3):
            if velocity[axis] > hi[axis]:
                change[axis] = hi[axis] - PROJECTION_MARGIN_M_S - velocity[axis]
            elif velocity[axis] < lo[axis]:
                change[axis] = lo[axis] + PROJECTION_MARGIN_M_S - velocity[axis]
        if not change.any():
            return corrected, True
        step = _weighted_least_squares(jacobian, change, movable, damping_sq)
        if not np.all(np.isfinite(step)):
            return corrected, False
        residual = np.zeros(3)
        for axis in range(3):
            if change[axis] != 0.0:
                residual[axis] = change[axis] - np.dot(jacobian[axis], step)
        step = step + _row_correction(jacobian, residual, movable)
        if not np.all(np.isfinite(step)):
            return corrected, False
        corrected = corrected + step
    return corrected, _within_stall_bounds(position, jacobian, corrected, dt, lower, upper, horizon, brake)


@compiled
def workspace_limit_joint_velocity(
    position: FloatArray,
    jacobian: FloatArray,
    qdot: FloatArray,
    dt: float,
    min_height: float,
    box_lower: FloatArray,
    box_upper: FloatArray,
    horizon: float,
    brake: float,
    damping_sq: float = 0.0,
    weights: FloatArray | None = None,
) -> Limited:
    """Remove from the joint velocity the camera velocity component that a stall would carry through the band.

    The final check on what is actually sent: the joint-space limits change
    the direction of the command, so the camera velocity ``J_v qdot`` may
    point out of the region even after :func:`workspace_limit_twist`, and if
    the loop stalls the arm goes on at ``qdot`` while the camera follows a
    curved path (joint rotations translate the camera, up to 16 mm in 0.1 s
    at 1 rad/s per joint). Without a stall the camera must stop on a face
    (``sqrt(2 brake distance)``, no further out on or beyond it); for each
    face the outward speed must also keep a stall of up to ``horizon`` plus
    braking at ``brake`` within the region grown by
    :data:`WORKSPACE_TOLERANCE_M` (:func:`outward_speed_limit` with the
    drift of the curved path), which may ask for a speed back inside. A
    component over its limit is brought to it by a least-squares change of
    ``qdot`` that keeps the rest of the camera twist, so the motion along the
    face and the rotation go on however close to the face the camera is,
    instead of the whole command being scaled to zero on a numerically
    outward component. Where the curvature is too large for that alone (fast
    joints right at a face), the whole motion is slowed as well, by the
    largest factor found (halving, then bisection) for which the correction
    succeeds: small factors always succeed, since the drift shrinks with
    the square of the factor and the correction of the linear velocity is
    exact.

    Parameters
    ----------
    position : (3,) float64 array
        Camera origin, base frame, m.
    jacobian : (6, n) float64 array
        World-aligned camera Jacobian ``[J_v; J_omega]`` (revolute joints).
    qdot : (n,) float64 array
        Joint velocity to be sent, rad/s.
    dt : float
        Cycle time, s, > 0.
    min_height : float
    box_lower, box_upper : (3,) float64 array
        The region, as in :func:`workspace_limit_twist`.
    horizon : float
        Longest time until the loop acts again, s, >= dt (command timeout plus a cycle).
    brake : float
        Deceleration of the camera once it acts, m/s^2, > 0.
    damping_sq : float, optional
        lambda^2 of the correction's least squares (the chain's); at least
        :data:`PROJECTION_DAMPING_SQ`.
    weights : (n,) float64 array, optional
        1 for joints the correction may change, 0 for those it must leave as
        they are (at a position limit); all 1 if omitted.

    Returns
    -------
    Limited
        ``value`` (n,) and whether ``qdot`` was changed. Zero only if no
        slowed, corrected velocity meets the bounds (the rows of ``J_v``
        dependent: a position singularity at a face).
    """
    lower, upper = camera_region(min_height, box_lower, box_upper)
    if _within_stall_bounds(position, jacobian, qdot, dt, lower, upper, horizon, brake):
        return Limited(qdot.copy(), False)
    movable = np.ones(qdot.size) if weights is None else weights
    damping = max(damping_sq, PROJECTION_DAMPING_SQ)
    corrected, ok = _project_outward(position, jacobian, qdot, dt, lower, upper, horizon, brake, movable, damping)
    if ok:
        return Limited(corrected, True)
    best = np.zeros(qdot.size)
    good, bad = 0.0, 1.0
    for _ in range(SLOWDOWN_HALVINGS):
        scale = 0.5 * bad
        corrected, ok = _project_outward(
            position, jacobian, qdot * scale, dt, lower, upper, horizon, brake, movable, damping
        )
        if ok:
            good, best = scale, corrected
            break
        bad = scale
    if good > 0.0:
        for _ in range(SLOWDOWN_BISECTIONS):
            scale = 0.5 * (good + bad)
            corrected, ok = _project_outward(
                position, jacobian, qdot * scale, dt, lower, upper, horizon, brake, movable, damping
            )
            if ok:
                good, best = scale, corrected
            else:
                bad = scale
    return Limited(best, True)
