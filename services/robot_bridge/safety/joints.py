"""The joint-space limits of the chain, compiled: speed (one scale for all joints), acceleration of the
leading joint (and the ramp to rest it gives), and the distance kept from the joint limits."""

from __future__ import annotations

import numpy as np
from numba.types import float64

from laif.common.geometry import FloatArray
from laif.common.kernels import VECTOR, compiled, compiled_for
from laif.common.workspace import Limited, rate_bounds

#: Relative slack of the acceleration limit. A ramp of an exact number of
#: steps ends a few ulps above ``a_max * dt``; without the slack it would
#: spend one extra cycle on a 1e-17 rad/s residue instead of reaching zero.
ACCELERATION_TOLERANCE = 1e-9


@compiled
def clamp_joint_speed(qdot: FloatArray, limit: float | FloatArray) -> Limited:
    """Scale all joint velocities by one factor so that ``|qdot_i| <= limit_i``.

    One factor keeps the direction of ``qdot``, hence the direction of the
    camera twist. A non-finite command becomes a stop.

    Parameters
    ----------
    qdot : (n,) float64 array
    limit : float or (n,) float64 array
        > 0, rad/s.

    Returns
    -------
    Limited
        ``value`` (n,) and whether it was scaled (or zeroed).
    """
    if not np.all(np.isfinite(qdot)):
        return Limited(np.zeros_like(qdot), True)
    ratio = (np.abs(qdot) / limit).max()
    if ratio <= 1.0:
        return Limited(qdot.copy(), False)
    # The division can land one ulp above the limit on the leading joint.
    return Limited(np.minimum(np.maximum(qdot / ratio, -limit), limit), True)


@compiled_for((VECTOR, VECTOR, float64, float64), (VECTOR, VECTOR, VECTOR, float64))
def limit_joint_acceleration(
    qdot_cmd: FloatArray, qdot_prev: FloatArray, a_max: float | FloatArray, dt: float
) -> Limited:
    """Bound the velocity change per cycle to ``a_max * dt`` on the leading joint.

    The change of all joints is scaled by one factor (URScript ``speedj``
    "acceleration of the leading axis"), so the change keeps its direction.

    Parameters
    ----------
    qdot_cmd, qdot_prev : (n,) float64 array
        Requested and previous joint velocities, rad/s.
    a_max : float or (n,) float64 array
        > 0, rad/s^2.
    dt : float
        Cycle time, s, > 0.

    Returns
    -------
    Limited
        ``value`` (n,) with ``|value - qdot_prev| <= a_max * dt`` (within
        :data:`ACCELERATION_TOLERANCE`), and whether the limit acted.
    """
    change = qdot_cmd - qdot_prev
    ratio = (np.abs(change) / (a_max * dt)).max()
    if ratio <= 1.0 + ACCELERATION_TOLERANCE:
        return Limited(qdot_cmd.copy(), False)
    return Limited(qdot_prev + change / ratio, True)


@compiled_for((VECTOR, float64, float64), (VECTOR, VECTOR, float64))
def ramp_to_rest(qdot_prev: FloatArray, a_max: float | FloatArray, dt: float) -> FloatArray:
    """One watchdog cycle towards rest: the acceleration limit with a zero command.

    Parameters
    ----------
    qdot_prev : (n,) float64 array
        Previous joint velocities, rad/s.
    a_max : float or (n,) float64 array
        Deceleration of the leading joint, rad/s^2, > 0.
    dt : float
        Cycle time, s, > 0.

    Returns
    -------
    (n,) array
        Velocities shrunk by one factor; exactly 0 after
        ``ceil(max|qdot_i / a_max_i| / dt)`` cycles.
    """
    return limit_joint_acceleration(np.zeros_like(qdot_prev), qdot_prev, a_max, dt).value


@compiled
def joint_position_limit(
    q: FloatArray,
    qdot: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    margin: float,
    dt: float,
    a_max: float | FloatArray | None = None,
) -> Limited:
    """Cut the joint velocity components that would cross ``[lower + margin, upper - margin]``.

    Each component towards a bound is reduced so that ``q + qdot dt`` stays
    inside (0 on or beyond the bound); motion away from a bound is kept.

    Parameters
    ----------
    q, qdot : (n,) float64 array
        Joint angles, rad, and velocities, rad/s.
    lower, upper : (n,) float64 array
        Joint limits, rad.
    margin : float
        Distance kept from the limits, rad, >= 0.
    dt : float
        Cycle time, s, > 0.
    a_max : float or (n,) float64 array, optional
        Deceleration available, rad/s^2. If given, the speed towards a bound
        is also capped at ``sqrt(2 a_max distance)`` so that the arm slows
        down in time instead of braking in one cycle at the bound.

    Returns
    -------
    Limited
        ``value`` (n,) and whether any component was cut.
    """
    lo, hi = rate_bounds(q, lower + margin, upper - margin, dt, a_max)
    limited = np.minimum(np.maximum(qdot, lo), hi)
    return Limited(limited, (limited != qdot).any())
