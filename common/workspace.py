"""The workspace rule: the camera stays inside an axis-aligned box above a minimum height.

Shared by the robot bridge's safety chain (``laif.services.robot_bridge.safety``, its first step and the
bounds its last step checks the sent joint velocity against) and the offline simulation, whose ideal camera
obeys the same rule. Compiled with numba as that chain is (:mod:`laif.common.kernels`): only
:func:`camera_region` compiles at import, for the robot loop; the rest compiles on its first call with a new
argument type (float64 arrays, not lists or tuples).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba.types import float64

from laif.common.geometry import FloatArray
from laif.common.kernels import VECTOR, compiled, compiled_for

#: How far beyond a workspace face the camera may ever get, m. The arm follows the command with a lag, the
#: loop may stall for up to the command timeout while the arm goes on, and the command is recomputed at each
#: new position, so the camera may end a little beyond a face it stops on, or drift there while sliding along
#: it; from there it is brought back (:func:`workspace_limit_twist`) and the motion along the face goes on
#: (the robot bridge's :func:`~laif.services.robot_bridge.safety.workspace_limit_joint_velocity` removes only
#: the outward component instead of freezing the arm on a numerically outward one).
WORKSPACE_TOLERANCE_M = 1e-3


class Limited(NamedTuple):
    """A limited value and whether the limit changed it (the result of every limit, the robot bridge's too)."""

    value: FloatArray
    active: bool


@compiled
def rate_bounds(
    x: FloatArray, lower: FloatArray, upper: FloatArray, dt: float | None, brake: float | FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Allowed rate interval ``[lo, hi]`` (lo <= 0 <= hi) of ``x`` inside ``[lower, upper]``.

    Outside (or on) a bound the rate towards it is 0, away from it unbounded,
    so a state that has crossed can always come back. With ``dt`` the rate
    towards a bound is also capped so that ``x + rate dt`` does not cross it;
    with ``brake`` (deceleration) capped at ``sqrt(2 brake distance)``, the
    speed from which the bound can still be reached at rest.
    """
    room_up = np.maximum(upper - x, 0.0)
    room_down = np.maximum(x - lower, 0.0)
    if dt is None:
        hi = np.where(room_up > 0.0, np.inf, 0.0)
        lo = np.where(room_down > 0.0, -np.inf, 0.0)
    else:
        hi, lo = room_up / dt, -room_down / dt
    if brake is not None:
        hi = np.minimum(hi, np.sqrt(2.0 * brake * room_up))
        lo = np.maximum(lo, -np.sqrt(2.0 * brake * room_down))
    return lo, hi


@compiled_for((float64, VECTOR, VECTOR))
def camera_region(min_height: float, box_lower: FloatArray, box_upper: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Box of allowed camera positions, its floor raised to ``min_height``: lower (3,) and upper (3,), m."""
    lower = box_lower.copy()
    lower[2] = max(lower[2], min_height)
    return lower, box_upper.copy()


@compiled
def stall_speed(budget: float, horizon: float, brake: float) -> float:
    """Largest speed ``v >= 0`` towards a face with ``v horizon + v^2 / (2 brake) <= budget``.

    A stall of the loop of up to ``horizon`` s covers ``v horizon`` before the
    loop can act, then braking at ``brake`` covers ``v^2 / (2 brake)``.

    Parameters
    ----------
    budget : float
        Distance available, m (0 if negative).
    horizon : float
        Longest stall, s, > 0.
    brake : float
        Deceleration, m/s^2, > 0.

    Returns
    -------
    float
        m/s, >= 0.
    """
    budget = max(budget, 0.0)
    # The root of v^2 / (2 brake) + v horizon - budget in the form without cancellation.
    return 2.0 * budget / (horizon + math.sqrt(horizon * horizon + 2.0 * budget / brake))


@compiled
def workspace_limit_twist(
    position: FloatArray,
    twist: FloatArray,
    min_height: float,
    box_lower: FloatArray,
    box_upper: FloatArray,
    dt: float | None = None,
    brake: float | None = None,
    horizon: float | None = None,
) -> Limited:
    """Remove the linear twist components that would take the camera out of the region.

    The region is the box with its floor raised to ``min_height``. On or
    beyond a face the velocity component towards it is zeroed; motion back
    inside and the angular velocity (which does not move the camera origin)
    are kept.

    Parameters
    ----------
    position : (3,) float64 array
        Camera origin in the base frame, m.
    twist : (6,) float64 array
        ``[v; omega]``, world frame, v the velocity of the camera origin.
    min_height : float
        Lowest allowed camera z, m.
    box_lower, box_upper : (3,) float64 array
        Axis-aligned box, m.
    dt : float, optional
        Cycle time, s. If given, components towards a face are also shortened
        so that ``position + v dt`` stays inside.
    brake : float, optional
        Deceleration available, m/s^2. If given, the speed towards a face is
        capped at ``sqrt(2 brake distance)``, and a camera beyond a face is
        brought back at ``sqrt(2 brake min(distance, tolerance))`` (from
        within :data:`WORKSPACE_TOLERANCE_M` the speed from which it stops on
        the face).
    horizon : float, optional
        Longest stall of the loop, s (only with ``brake``). If given, the
        speed towards a face is also capped at :func:`stall_speed` of the
        distance plus :data:`WORKSPACE_TOLERANCE_M`: a stall then braking
        ends within the band.

    Returns
    -------
    Limited
        ``value`` (6,) and whether any component was cut (or a return added).
    """
    lower, upper = camera_region(min_height, box_lower, box_upper)
    lo, hi = rate_bounds(position, lower, upper, dt, brake)
    if brake is not None:
        for axis in range(3):
            below = lower[axis] - position[axis]
            above = position[axis] - upper[axis]
            # Beyond the band too: a camera that got there (a stall longer than planned) must not stay there.
            if below > 0.0:
                lo[axis] = math.sqrt(2.0 * brake * min(below, WORKSPACE_TOLERANCE_M))
            elif above > 0.0:
                hi[axis] = -math.sqrt(2.0 * brake * min(above, WORKSPACE_TOLERANCE_M))
            if horizon is not None:
                hi[axis] = min(hi[axis], stall_speed(WORKSPACE_TOLERANCE_M - above, horizon, brake))
                lo[axis] = max(lo[axis], -stall_speed(WORKSPACE_TOLERANCE_M - below, horizon, brake))
    limited = twist.copy()
    limited[:3] = np.minimum(np.maximum(twist[:3], lo), hi)
    return Limited(limited, (limited[:3] != twist[:3]).any())
