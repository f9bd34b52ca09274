"""Safety layer between the commanded camera twist and the joint velocity command.

Every function is pure and cheap enough for the 500 Hz loop. Limits return a
:class:`Limited` (value, active flag) so the caller can log which one acted.
:func:`limit_command` chains them in the order that matters for safety:

1. :func:`workspace_limit_twist` removes the Cartesian components that would
   take the camera below the minimum height or out of the box, before IK,
   so the rest of the twist is still followed (the camera slides along the
   boundary); it brakes the approach to a face at a Cartesian deceleration,
   slow enough that a stall of the loop cannot carry the camera through the
   tolerance band, and brings back a camera that ended beyond a face;
2. :func:`singularity_damping` (of :func:`capped_smallest_singular_value`) +
   :func:`damped_least_squares` map the twist to joint velocities, with
   damping only near singularities;
3. :func:`clamp_joint_speed` scales uniformly, keeping the Cartesian direction;
4. :func:`limit_joint_acceleration` bounds the change per cycle;
5. :func:`joint_position_limit` and 6. :func:`workspace_limit_joint_velocity`
   come last so that they win over the acceleration limit: the acceleration
   limit makes the arm keep moving while it slows down (so the camera may
   still head for a face that step 1 already braked for), and only the last
   two see the velocity that is actually sent. Step 6 looks ahead over a
   stall of the loop (up to the command timeout, the arm going on at the sent
   joint velocity along its curved path) plus the braking distance, and
   removes only the camera velocity component that would cross the band; a
   uniform scale puts the result back within the joint speed and position
   limits, which keeps the look-ahead (it only shrinks every term of it).

The acceleration limit scales the change of all joints together, the
"leading axis" semantics of URScript ``speedj``/``stopj``, so a start or a
stop keeps the direction of motion; :func:`ramp_to_rest` is that limit
towards zero.

The functions are compiled with numba (``nopython``, IEEE float semantics as
numpy, cached on disk). Interpreted, the chain cost about 50 us per cycle
back to back and 100-200 us in the running loop, mostly numpy's per-call
overhead on 6-vectors; compiled, one call of the chain costs about 10 us.
:func:`limit_command` and :func:`limit_joint_velocity` take the
:class:`SafetyLimits` object and run their chain in one compiled call. The
functions the robot loop calls are compiled at import for float64 arrays
(C-contiguous) and floats, so no cycle ever waits for the compiler; the
first import on a machine compiles for about 15 s, later ones load the
cache. The other functions compile on their first call with a new argument
type; they too take float64 arrays, not lists or tuples.
"""

from __future__ import annotations

import math
from functools import cached_property
from typing import Any, NamedTuple

import numpy as np
from numba import njit, typeof
from numba.types import float64
from numpy.typing import ArrayLike
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from laif.common.geometry import FloatArray
from laif.common.messages import Joints6, Vec3
from laif.services.robot_bridge.kinematics import JOINT_LOWER, JOINT_SPEED_MAX, JOINT_UPPER

#: Relative slack of the acceleration limit. A ramp of an exact number of
#: steps ends a few ulps above ``a_max * dt``; without the slack it would
#: spend one extra cycle on a 1e-17 rad/s residue instead of reaching zero.
ACCELERATION_TOLERANCE = 1e-9

#: How far beyond a workspace face the camera may ever get, m. The arm
#: follows the command with a lag, the loop may stall for up to the command
#: timeout while the arm goes on, and the command is recomputed at each new
#: position, so the camera may end a little beyond a face it stops on, or
#: drift there while sliding along it; from there it is brought back
#: (:func:`workspace_limit_twist`) and the motion along the face goes on
#: (:func:`workspace_limit_joint_velocity` removes only the outward component
#: instead of freezing the arm on a numerically outward one).
WORKSPACE_TOLERANCE_M = 1e-3

#: Order of the Taylor expansion of the camera path over a stall in
#: :func:`camera_path_derivatives`; the rest is bounded (:func:`_path_drift`).
#: At up to 1 rad/s per joint the camera path of a 0.1 s stall leaves the
#: straight line ``J_v qdot t`` by up to 16 mm; 2 mm are left after the
#: second order, 0.015 mm after the fourth (bounded by 0.02 mm typically,
#: 0.6 mm at the worst of 3000 random configurations and velocities).
PATH_ORDER = 4
_BINOMIAL = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0, 0.0], [1.0, 2.0, 1.0, 0.0, 0.0],
                      [1.0, 3.0, 3.0, 1.0, 0.0], [1.0, 4.0, 6.0, 4.0, 1.0]])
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

#: Names of the limits of :func:`limit_joint_velocity`, in pipeline order.
JOINT_LIMIT_NAMES = ("joint_speed", "joint_acceleration", "joint_position")
#: Names of the limits of :func:`limit_command`, in pipeline order.
LIMIT_NAMES = ("workspace", "singularity", *JOINT_LIMIT_NAMES, "workspace_prediction")

# Division by zero gives inf/nan as in numpy (numba's default raises), so a
# degenerate input ends in clamp_joint_speed's stop instead of an exception.
_compiled = njit(cache=True, error_model="numpy")
_VECTOR = float64[::1]
_MATRIX = float64[:, ::1]


def _compiled_for(*signatures: tuple) -> Any:
    """Compile at import for exactly these argument types (the functions the robot loop calls).

    A call from the loop then never waits for the compiler, and an argument
    of another type raises ``TypeError`` instead of compiling mid-cycle.
    """
    return njit(list(signatures), cache=True, error_model="numpy")


class Limited(NamedTuple):
    """A limited value and whether the limit changed it."""

    value: FloatArray
    active: bool


class Command(NamedTuple):
    """Output of :func:`limit_command`.

    Attributes
    ----------
    qdot : (6,) array
        Joint velocity to send, rad/s.
    damping_sq : float
        lambda^2 used by the damped least squares (0 away from singularities).
    active : tuple of str
        Names of the limits that changed the command, in pipeline order, from
        :data:`LIMIT_NAMES`.
    """

    qdot: FloatArray
    damping_sq: float
    active: tuple[str, ...]


class SafetyLimits(BaseModel):
    """Safety parameters of the robot loop, validated on construction (the robot bridge's ``limits`` section).

    Attributes
    ----------
    joint_speed_rad_s : float
        Joint speed limit, in (0, pi] (pi is the UR5e hardware maximum).
    joint_acceleration_rad_s2 : float
        Acceleration of the leading joint, > 0.
    joint_position_margin_rad : float
        Distance kept from each joint limit, >= 0.
    joint_lower_rad, joint_upper_rad : tuple of 6 float
        Joint limits, within the UR5e hardware range +-2 pi and more than
        two margins apart.
    min_camera_height_m : float
        Lowest allowed camera z in the base frame (the reference stops
        downward motion below 0.20 m). Within the box's z range. Like every
        workspace face it holds to :data:`WORKSPACE_TOLERANCE_M` (1 mm).
    workspace_lower_m, workspace_upper_m : tuple of 3 float
        Axis-aligned box for the camera origin in the base frame. The
        default encloses the UR5e reach (0.85 m) above the base plane.
    workspace_deceleration_m_s2 : float
        Deceleration of the camera towards a workspace face, > 0: the
        speed towards a face is capped at ``sqrt(2 a distance)`` so that the
        arm, which follows the command with a lag, stops on the face instead
        of overshooting it, and so that ``v T + v^2 / (2 a)`` (a stall of the
        loop of up to ``T = command_timeout_s``, then braking) stays within the
        distance plus :data:`WORKSPACE_TOLERANCE_M`. It must stay below what
        ``joint_acceleration_rad_s2`` gives at the camera: with 2 rad/s^2,
        0.5 m/s^2 stops a 0.4 m/s dive within 0.01 mm of the floor, 1.0 m/s^2
        overshoots by 2 mm.
    singular_value_threshold : float
        Smallest singular value of the camera Jacobian below which damping
        starts, > 0. At the start configurations of SPEC section 6 the
        smallest singular value is 0.12-0.19, so the default keeps the IK
        exact there.
    damping_max : float
        lambda at a singularity, >= 0. Equal to the threshold, the joint
        speed per unit twist is bounded by 1 / threshold and never peaks
        inside the damped region.
    command_timeout_s : float
        Age after which a twist command is stale and the watchdog ramps
        to rest (MoveIt Servo halts after 0.1 s), > 0. Also the longest stall
        of the loop the workspace limit plans for: a longer one trips the
        watchdog. The robot bridge sets it from ``loop.command_timeout_s``.

    Raises
    ------
    pydantic.ValidationError
        A ``ValueError`` naming the offending field.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    joint_speed_rad_s: float = Field(default=1.0, gt=0.0, le=JOINT_SPEED_MAX)
    joint_acceleration_rad_s2: float = Field(default=2.0, gt=0.0)
    joint_position_margin_rad: float = Field(default=0.05, ge=0.0)
    joint_lower_rad: Joints6 = tuple(JOINT_LOWER.tolist())
    joint_upper_rad: Joints6 = tuple(JOINT_UPPER.tolist())
    min_camera_height_m: float = 0.20
    workspace_lower_m: Vec3 = (-0.85, -0.85, 0.0)
    workspace_upper_m: Vec3 = (0.85, 0.85, 1.0)
    workspace_deceleration_m_s2: float = Field(default=0.5, gt=0.0)
    singular_value_threshold: float = Field(default=0.1, gt=0.0)
    damping_max: float = Field(default=0.1, ge=0.0)
    command_timeout_s: float = Field(default=0.1, gt=0.0)

    @field_validator("joint_lower_rad", "joint_upper_rad")
    @classmethod
    def _within_hardware_range(cls, value: Joints6, info: ValidationInfo) -> Joints6:
        if not np.all((JOINT_LOWER <= value) & (np.asarray(value) <= JOINT_UPPER)):
            raise ValueError(f"{info.field_name} must be within the UR5e range +-2 pi, got {value}")
        return value

    @model_validator(mode="after")
    def _consistent(self) -> SafetyLimits:
        if not np.all(np.subtract(self.joint_upper_rad, self.joint_lower_rad) > 2.0 * self.joint_position_margin_rad):
            raise ValueError("joint_upper_rad must exceed joint_lower_rad by more than two joint_position_margin_rad")
        if not all(lo < hi for lo, hi in zip(self.workspace_lower_m, self.workspace_upper_m)):
            raise ValueError("workspace_upper_m must exceed workspace_lower_m on every axis, got "
                             f"{self.workspace_lower_m} and {self.workspace_upper_m}")
        if not self.workspace_lower_m[2] <= self.min_camera_height_m < self.workspace_upper_m[2]:
            raise ValueError(f"min_camera_height_m must be within the workspace z range, got {self.min_camera_height_m}")
        return self

    @cached_property
    def arrays(self) -> LimitArrays:
        """The limits in the form the compiled chain takes (computed once per instance)."""
        # Floats and float64 arrays throughout: another type would compile another version of the chain.
        return LimitArrays(
            float(self.joint_speed_rad_s),
            float(self.joint_acceleration_rad_s2),
            as_vector(self.joint_lower_rad),
            as_vector(self.joint_upper_rad),
            float(self.joint_position_margin_rad),
            float(self.min_camera_height_m),
            as_vector(self.workspace_lower_m),
            as_vector(self.workspace_upper_m),
            float(self.workspace_deceleration_m_s2),
            float(self.singular_value_threshold),
            float(self.damping_max),
            float(self.command_timeout_s),
        )


class LimitArrays(NamedTuple):
    """:class:`SafetyLimits` as floats and float64 arrays, the argument of the compiled chain."""

    joint_speed_rad_s: float
    joint_acceleration_rad_s2: float
    joint_lower_rad: FloatArray
    joint_upper_rad: FloatArray
    joint_position_margin_rad: float
    min_camera_height_m: float
    workspace_lower_m: FloatArray
    workspace_upper_m: FloatArray
    workspace_deceleration_m_s2: float
    singular_value_threshold: float
    damping_max: float
    command_timeout_s: float


def as_vector(values: ArrayLike) -> FloatArray:
    """``values`` as a C-contiguous float64 array (no copy if it is one): the argument type of the chain."""
    return np.ascontiguousarray(values, dtype=np.float64)


_LIMITS = typeof(SafetyLimits().arrays)


@_compiled
def _cholesky(matrix: FloatArray) -> tuple[FloatArray, bool]:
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


@_compiled
def _cholesky_solve(lower: FloatArray, rhs: FloatArray) -> FloatArray:
    """``x`` with ``L L^T x = rhs`` for the lower factor ``L`` (n, n) of :func:`_cholesky`."""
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


@_compiled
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
    if _cholesky(gram - cap * cap * np.eye(gram.shape[0]))[1]:
        return cap
    return min(cap, math.sqrt(max(np.linalg.eigvalsh(gram)[0], 0.0)))


@_compiled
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


@_compiled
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
    lower, positive_definite = _cholesky(jacobian @ jacobian.T + damping_sq * np.eye(jacobian.shape[0]))
    if not positive_definite:
        return np.full(jacobian.shape[1], np.nan)
    return jacobian.T @ _cholesky_solve(lower, twist)


@_compiled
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


@_compiled_for((_VECTOR, _VECTOR, float64, float64), (_VECTOR, _VECTOR, _VECTOR, float64))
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


@_compiled_for((_VECTOR, float64, float64), (_VECTOR, _VECTOR, float64))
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


@_compiled
def _rate_bounds(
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


@_compiled_for((float64, _VECTOR, _VECTOR))
def camera_region(min_height: float, box_lower: FloatArray, box_upper: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Box of allowed camera positions, its floor raised to ``min_height``: lower (3,) and upper (3,), m."""
    lower = box_lower.copy()
    lower[2] = max(lower[2], min_height)
    return lower, box_upper.copy()


@_compiled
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
    lo, hi = _rate_bounds(q, lower + margin, upper - margin, dt, a_max)
    limited = np.minimum(np.maximum(qdot, lo), hi)
    return Limited(limited, (limited != qdot).any())


@_compiled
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


@_compiled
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
    lo, hi = _rate_bounds(position, lower, upper, dt, brake)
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


@_compiled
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


@_compiled
def _spin_and_reach(jacobian: FloatArray, qdot: FloatArray) -> tuple[float, float]:
    """``s = sum |qdot_i| |omega_i|``, rad/s, and ``rho = max |J_v,i|``, m (the camera's farthest joint axis)."""
    spin = 0.0
    reach = 0.0
    for i in range(qdot.size):
        spin += abs(qdot[i]) * math.sqrt(jacobian[3, i] ** 2 + jacobian[4, i] ** 2 + jacobian[5, i] ** 2)
        reach = max(reach, math.sqrt(jacobian[0, i] ** 2 + jacobian[1, i] ** 2 + jacobian[2, i] ** 2))
    return spin, reach


@_compiled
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


@_compiled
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


@_compiled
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
    nominal_lo, nominal_hi = _rate_bounds(position, lower, upper, dt, brake)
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


@_compiled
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


@_compiled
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


@_compiled
def _weighted_least_squares(
    jacobian: FloatArray, twist: FloatArray, weights: FloatArray, damping_sq: float
) -> FloatArray:
    """``W J^T (J W J^T + lambda^2 I)^-1 twist`` (n,): :func:`damped_least_squares` moving only joints with weight."""
    weighted = jacobian * weights
    lower, positive_definite = _cholesky(weighted @ jacobian.T + damping_sq * np.eye(jacobian.shape[0]))
    if not positive_definite:
        return np.full(jacobian.shape[1], np.nan)
    return weighted.T @ _cholesky_solve(lower, twist)


@_compiled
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
    lower, positive_definite = _cholesky(weighted @ rows.T)
    if not positive_definite:
        return np.zeros(jacobian.shape[1])
    return weighted.T @ _cholesky_solve(lower, change[axes])


@_compiled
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


@_compiled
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
        corrected, ok = _project_outward(position, jacobian, qdot * scale, dt, lower, upper, horizon, brake,
                                         movable, damping)
        if ok:
            good, best = scale, corrected
            break
        bad = scale
    if good > 0.0:
        for _ in range(SLOWDOWN_BISECTIONS):
            scale = 0.5 * (good + bad)
            corrected, ok = _project_outward(position, jacobian, qdot * scale, dt, lower, upper, horizon, brake,
                                             movable, damping)
            if ok:
                good, best = scale, corrected
            else:
                bad = scale
    return Limited(best, True)


@_compiled
def _scale_into(qdot: FloatArray, lo: FloatArray, hi: FloatArray) -> Limited:
    """``qdot`` (n,) times the largest factor in [0, 1] that puts it within ``[lo, hi]`` (lo <= 0 <= hi)."""
    scale = 1.0
    for v, v_lo, v_hi in zip(qdot, lo, hi):
        if v > v_hi:
            scale = min(scale, v_hi / v)
        elif v < v_lo:
            scale = min(scale, v_lo / v)
    if scale == 1.0:
        return Limited(qdot.copy(), False)
    return Limited(qdot * scale, True)


@_compiled_for((_LIMITS, _VECTOR, _VECTOR, _VECTOR, float64))
def _limit_joint_velocity(
    limits: LimitArrays, q: FloatArray, qdot: FloatArray, qdot_prev: FloatArray, dt: float
) -> tuple[FloatArray, tuple[bool, bool, bool]]:
    speed = clamp_joint_speed(qdot, limits.joint_speed_rad_s)
    acceleration = limit_joint_acceleration(speed.value, qdot_prev, limits.joint_acceleration_rad_s2, dt)
    position = joint_position_limit(q, acceleration.value, limits.joint_lower_rad, limits.joint_upper_rad,
                                    limits.joint_position_margin_rad, dt, limits.joint_acceleration_rad_s2)
    return position.value, (speed.active, acceleration.active, position.active)


@_compiled_for((_LIMITS, _VECTOR, _VECTOR, _MATRIX, _VECTOR, _VECTOR, float64))
def _limit_command(
    limits: LimitArrays,
    q: FloatArray,
    position: FloatArray,
    jacobian: FloatArray,
    twist: FloatArray,
    qdot_prev: FloatArray,
    dt: float,
) -> tuple[FloatArray, float, tuple[bool, bool, bool, bool, bool, bool]]:
    # Until the loop acts again: a stall of up to the command timeout (a longer one trips the watchdog), then a cycle.
    horizon = limits.command_timeout_s + dt
    workspace = workspace_limit_twist(position, twist, limits.min_camera_height_m, limits.workspace_lower_m,
                                      limits.workspace_upper_m, dt, limits.workspace_deceleration_m_s2, horizon)
    threshold = limits.singular_value_threshold
    damping_sq = singularity_damping(capped_smallest_singular_value(jacobian, threshold), threshold,
                                     limits.damping_max)
    qdot = damped_least_squares(jacobian, workspace.value, damping_sq)
    qdot, (speed, acceleration, joint_position) = _limit_joint_velocity(limits, q, qdot, qdot_prev, dt)
    joint_lo, joint_hi = _rate_bounds(q, limits.joint_lower_rad + limits.joint_position_margin_rad,
                                      limits.joint_upper_rad - limits.joint_position_margin_rad, dt, limits.joint_acceleration_rad_s2)
    joint_lo = np.maximum(joint_lo, -limits.joint_speed_rad_s)
    joint_hi = np.minimum(joint_hi, limits.joint_speed_rad_s)
    # A joint held at its position limit must stay out of the correction, or the scale below would stop the arm.
    movable = ((joint_lo < 0.0) & (joint_hi > 0.0)).astype(np.float64)
    prediction = workspace_limit_joint_velocity(position, jacobian, qdot, dt, limits.min_camera_height_m,
                                                limits.workspace_lower_m, limits.workspace_upper_m, horizon,
                                                limits.workspace_deceleration_m_s2, damping_sq, movable)
    # The correction may speed up a joint; the uniform scale back keeps the workspace bound (it only shrinks it).
    joints = _scale_into(prediction.value, joint_lo, joint_hi)
    return (joints.value, damping_sq,
            (workspace.active, damping_sq > 0.0, speed, acceleration, joint_position,
             prediction.active or joints.active))


def _active(names: tuple[str, ...], flags: tuple[bool, ...]) -> tuple[str, ...]:
    return tuple(name for name, flag in zip(names, flags) if flag)


def limit_joint_velocity(
    limits: SafetyLimits, q: ArrayLike, qdot: ArrayLike, qdot_prev: ArrayLike, dt: float
) -> tuple[FloatArray, tuple[str, ...]]:
    """Steps 3-5 of :func:`limit_command` for a joint velocity command (also a joint move's).

    Parameters
    ----------
    limits : SafetyLimits
    q : (6,) array
        Measured joint angles, rad.
    qdot : (6,) array
        Requested joint velocity, rad/s.
    qdot_prev : (6,) array
        Joint velocity sent in the previous cycle, rad/s.
    dt : float
        Cycle time, s.

    Returns
    -------
    qdot : (6,) array
        Within the joint speed, acceleration and position limits.
    active : tuple of str
        Names of the limits that acted, from :data:`JOINT_LIMIT_NAMES`.
    """
    qdot, flags = _limit_joint_velocity(limits.arrays, as_vector(q), as_vector(qdot), as_vector(qdot_prev), float(dt))
    return qdot, _active(JOINT_LIMIT_NAMES, flags)


def limit_command(
    limits: SafetyLimits,
    q: ArrayLike,
    position: ArrayLike,
    jacobian: ArrayLike,
    twist: ArrayLike,
    qdot_prev: ArrayLike,
    dt: float,
) -> Command:
    """One cycle of the safety pipeline: camera twist in, joint velocity to send out.

    Parameters
    ----------
    limits : SafetyLimits
    q : (6,) array
        Measured joint angles, rad.
    position : (3,) array
        Camera origin at ``q``, base frame, m.
    jacobian : (6, 6) array
        Camera Jacobian at ``q`` (world-aligned, ``[v; omega]``).
    twist : (6,) array
        Commanded camera twist ``[v; omega]``, world frame.
    qdot_prev : (6,) array
        Joint velocity sent in the previous cycle, rad/s.
    dt : float
        Cycle time, s.

    Returns
    -------
    Command
    """
    qdot, damping_sq, flags = _limit_command(limits.arrays, as_vector(q), as_vector(position), as_vector(jacobian),
                                             as_vector(twist), as_vector(qdot_prev), float(dt))
    return Command(qdot, damping_sq, _active(LIMIT_NAMES, flags))


def brake_command(
    limits: SafetyLimits,
    q: ArrayLike,
    position: ArrayLike,
    jacobian: ArrayLike,
    qdot_prev: ArrayLike,
    dt: float,
) -> Command:
    """Ramp to rest at the acceleration limit through the workspace checks (the watchdog's and stop's command).

    A plain ramp keeps the camera on its course while it decelerates: after a stall that course can cross a
    workspace face by millimetres, so a moving arm brakes as :func:`limit_command` of a zero twist does. An
    arm at rest stays exactly at rest. Arguments as :func:`limit_command`.
    """
    previous = as_vector(qdot_prev)
    if not np.any(previous):
        return Command(np.zeros(6), 0.0, ())
    return limit_command(limits, q, position, jacobian, np.zeros(6), previous, dt)
