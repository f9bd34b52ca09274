"""Safety layer between the commanded camera twist and the joint velocity command.

Every function is pure and cheap enough for the 500 Hz loop. Limits return a
:class:`Limited` (value, active flag) so the caller can log which one acted.
:func:`limit_command` chains them in the order that matters for safety:

1. :func:`workspace_limit_twist` removes the Cartesian components that would
   take the camera below the minimum height or out of the box, before IK,
   so the rest of the twist is still followed (the camera slides along the
   boundary);
2. :func:`singularity_damping` + :func:`damped_least_squares` map the twist to
   joint velocities, with damping only near singularities;
3. :func:`clamp_joint_speed` scales uniformly, keeping the Cartesian direction;
4. :func:`limit_joint_acceleration` bounds the change per cycle;
5. :func:`joint_position_limit` and 6. :func:`workspace_limit_joint_velocity`
   come last so that they win over the acceleration limit: the acceleration
   limit makes the arm keep moving while it slows down, and only the last two
   see the velocity that is actually sent. Both only shrink velocities, so the
   speed limit of step 3 still holds.

The acceleration limit scales the change of all joints together, the
"leading axis" semantics of URScript ``speedj``/``stopj``, so a start or a
stop keeps the direction of motion; :func:`ramp_to_rest` is that limit
towards zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray
from laif.services.robot_bridge.kinematics import JOINT_LOWER, JOINT_SPEED_MAX, JOINT_UPPER, N_JOINTS

#: Relative slack of the acceleration limit. A ramp of an exact number of
#: steps ends a few ulps above ``a_max * dt``; without the slack it would
#: spend one extra cycle on a 1e-17 rad/s residue instead of reaching zero.
ACCELERATION_TOLERANCE = 1e-9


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
        ``"workspace"``, ``"singularity"``, ``"joint_speed"``,
        ``"joint_acceleration"``, ``"joint_position"``, ``"workspace_prediction"``.
    """

    qdot: FloatArray
    damping_sq: float
    active: tuple[str, ...]


def _require(condition: bool, field: str, message: str) -> None:
    if not condition:
        raise ValueError(f"SafetyLimits.{field} {message}")


@dataclass(frozen=True)
class SafetyLimits:
    """Safety parameters of the robot loop, validated on construction.

    Attributes
    ----------
    joint_speed : float
        Joint speed limit, rad/s, in (0, pi] (pi is the UR5e hardware maximum).
    joint_acceleration : float
        Acceleration of the leading joint, rad/s^2, > 0.
    joint_position_margin : float
        Distance kept from each joint limit, rad, >= 0.
    joint_lower, joint_upper : tuple of 6 float
        Joint limits, rad, within the UR5e hardware range +-2 pi and more
        than two margins apart.
    min_camera_height : float
        Lowest allowed camera z in the base frame, m (the reference stops
        downward motion below 0.20 m). Within the box's z range.
    workspace_lower, workspace_upper : tuple of 3 float
        Axis-aligned box for the camera origin in the base frame, m. The
        default encloses the UR5e reach (0.85 m) above the base plane.
    singular_value_threshold : float
        Smallest singular value of the camera Jacobian below which damping
        starts, > 0. At the start configurations of SPEC section 6 the
        smallest singular value is 0.12-0.19, so the default keeps the IK
        exact there.
    damping_max : float
        lambda at a singularity, >= 0. Equal to the threshold, the joint
        speed per unit twist is bounded by 1 / threshold and never peaks
        inside the damped region.
    command_timeout : float
        Age, s, after which a twist command is stale and the watchdog ramps
        to rest (MoveIt Servo halts after 0.1 s), > 0.

    Raises
    ------
    ValueError
        Naming the offending field.
    """

    joint_speed: float = 1.0
    joint_acceleration: float = 2.0
    joint_position_margin: float = 0.05
    joint_lower: tuple[float, ...] = tuple(JOINT_LOWER.tolist())
    joint_upper: tuple[float, ...] = tuple(JOINT_UPPER.tolist())
    min_camera_height: float = 0.20
    workspace_lower: tuple[float, ...] = (-0.85, -0.85, 0.0)
    workspace_upper: tuple[float, ...] = (0.85, 0.85, 1.0)
    singular_value_threshold: float = 0.1
    damping_max: float = 0.1
    command_timeout: float = 0.1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (float, int)):
                _require(math.isfinite(value), f.name, f"must be finite, got {value}")
            else:
                # Tuples keep the frozen dataclass hashable and immutable.
                value = tuple(float(v) for v in value)
                _require(all(map(math.isfinite, value)), f.name, f"must be finite, got {value}")
                object.__setattr__(self, f.name, value)
        _require(
            0.0 < self.joint_speed <= JOINT_SPEED_MAX,
            "joint_speed",
            f"must be in (0, {JOINT_SPEED_MAX}] (UR5e maximum), got {self.joint_speed}",
        )
        _require(self.joint_acceleration > 0.0, "joint_acceleration", f"must be > 0, got {self.joint_acceleration}")
        _require(
            self.joint_position_margin >= 0.0,
            "joint_position_margin",
            f"must be >= 0, got {self.joint_position_margin}",
        )
        for name in ("joint_lower", "joint_upper"):
            value = getattr(self, name)
            _require(len(value) == N_JOINTS, name, f"must have {N_JOINTS} entries, got {len(value)}")
            within = np.all((JOINT_LOWER <= value) & (np.asarray(value) <= JOINT_UPPER))
            _require(bool(within), name, f"must be within the UR5e range +-2 pi, got {value}")
        _require(
            bool(np.all(np.subtract(self.joint_upper, self.joint_lower) > 2.0 * self.joint_position_margin)),
            "joint_upper",
            "must exceed joint_lower by more than two joint_position_margin",
        )
        for name in ("workspace_lower", "workspace_upper"):
            _require(len(getattr(self, name)) == 3, name, f"must have 3 entries, got {len(getattr(self, name))}")
        _require(
            all(lo < hi for lo, hi in zip(self.workspace_lower, self.workspace_upper)),
            "workspace_upper",
            "must exceed workspace_lower on every axis",
        )
        _require(
            self.workspace_lower[2] <= self.min_camera_height < self.workspace_upper[2],
            "min_camera_height",
            f"must be within the workspace z range, got {self.min_camera_height}",
        )
        _require(self.singular_value_threshold > 0.0, "singular_value_threshold", "must be > 0")
        _require(self.damping_max >= 0.0, "damping_max", "must be >= 0")
        _require(self.command_timeout > 0.0, "command_timeout", "must be > 0")


def singularity_damping(jacobian: ArrayLike, sigma_threshold: float, lambda_max: float) -> float:
    """Damping factor lambda^2 for :func:`damped_least_squares`.

    ``lambda^2 = (1 - (s_min / sigma_threshold)^2) lambda_max^2`` when the
    smallest singular value ``s_min`` is below the threshold, else 0
    (Nakamura & Hanafusa 1986, Chiaverini 1997): continuous in ``s_min``, and
    the IK is exact away from singularities.

    Parameters
    ----------
    jacobian : (6, n) array
    sigma_threshold : float
        > 0, same units as the singular values.
    lambda_max : float
        lambda at ``s_min = 0``.

    Returns
    -------
    float
        lambda^2 in [0, lambda_max^2].
    """
    s_min = float(np.linalg.svd(jacobian, compute_uv=False)[-1])
    if s_min >= sigma_threshold:
        return 0.0
    return (1.0 - (s_min / sigma_threshold) ** 2) * lambda_max**2


def damped_least_squares(jacobian: ArrayLike, twist: ArrayLike, damping_sq: float) -> FloatArray:
    """Joint velocities ``J^T (J J^T + lambda^2 I)^-1 twist``.

    Parameters
    ----------
    jacobian : (6, n) array
    twist : (6,) array
        ``[v; omega]`` in the Jacobian's convention.
    damping_sq : float
        lambda^2 (not lambda), e.g. from :func:`singularity_damping`. With 0 the
        result is the exact inverse, which needs a full-rank Jacobian.

    Returns
    -------
    (n,) array
        Joint velocities. Each singular direction ``s`` of the Jacobian gets
        the gain ``s / (s^2 + lambda^2)`` <= ``1 / (2 lambda)``.
    """
    j = np.asarray(jacobian, dtype=float)
    gram = j @ j.T
    # Strided diagonal write: np.diag_indices_from costs ~10x more per cycle.
    gram.flat[:: gram.shape[0] + 1] += damping_sq
    return j.T @ np.linalg.solve(gram, np.asarray(twist, dtype=float))


def clamp_joint_speed(qdot: ArrayLike, limit: float | ArrayLike) -> Limited:
    """Scale all joint velocities by one factor so that ``|qdot_i| <= limit_i``.

    One factor keeps the direction of ``qdot``, hence the direction of the
    camera twist. A non-finite command becomes a stop.

    Parameters
    ----------
    qdot : (n,) array
    limit : float or (n,) array
        > 0, rad/s.

    Returns
    -------
    Limited
        ``value`` (n,) and whether it was scaled (or zeroed).
    """
    qdot = np.asarray(qdot, dtype=float)
    if not np.all(np.isfinite(qdot)):
        return Limited(np.zeros_like(qdot), True)
    ratio = float((np.abs(qdot) / limit).max())
    if ratio <= 1.0:
        return Limited(qdot, False)
    # The division can land one ulp above the limit on the leading joint.
    return Limited(np.minimum(np.maximum(qdot / ratio, -np.asarray(limit)), limit), True)


def limit_joint_acceleration(
    qdot_cmd: ArrayLike, qdot_prev: ArrayLike, a_max: float | ArrayLike, dt: float
) -> Limited:
    """Bound the velocity change per cycle to ``a_max * dt`` on the leading joint.

    The change of all joints is scaled by one factor (URScript ``speedj``
    "acceleration of the leading axis"), so the change keeps its direction.

    Parameters
    ----------
    qdot_cmd, qdot_prev : (n,) array
        Requested and previous joint velocities, rad/s.
    a_max : float or (n,) array
        > 0, rad/s^2.
    dt : float
        Cycle time, s, > 0.

    Returns
    -------
    Limited
        ``value`` (n,) with ``|value - qdot_prev| <= a_max * dt`` (within
        :data:`ACCELERATION_TOLERANCE`), and whether the limit acted.
    """
    qdot_cmd = np.asarray(qdot_cmd, dtype=float)
    qdot_prev = np.asarray(qdot_prev, dtype=float)
    change = qdot_cmd - qdot_prev
    ratio = float((np.abs(change) / (np.asarray(a_max) * dt)).max())
    if ratio <= 1.0 + ACCELERATION_TOLERANCE:
        return Limited(qdot_cmd, False)
    return Limited(qdot_prev + change / ratio, True)


def ramp_to_rest(qdot_prev: ArrayLike, a_max: float | ArrayLike, dt: float) -> FloatArray:
    """One watchdog cycle towards rest: the acceleration limit with a zero command.

    Parameters
    ----------
    qdot_prev : (n,) array
        Previous joint velocities, rad/s.
    a_max : float or (n,) array
        Deceleration of the leading joint, rad/s^2, > 0.
    dt : float
        Cycle time, s, > 0.

    Returns
    -------
    (n,) array
        Velocities shrunk by one factor; exactly 0 after
        ``ceil(max|qdot_i / a_max_i| / dt)`` cycles.
    """
    qdot_prev = np.asarray(qdot_prev, dtype=float)
    return limit_joint_acceleration(np.zeros_like(qdot_prev), qdot_prev, a_max, dt).value


def _rate_bounds(
    x: FloatArray, lower: FloatArray, upper: FloatArray, dt: float | None, brake: float | ArrayLike | None = None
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


def camera_region(min_height: float, box_lower: ArrayLike, box_upper: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Box of allowed camera positions, its floor raised to ``min_height``."""
    lower = np.array(box_lower, dtype=float)
    lower[2] = max(lower[2], min_height)
    return lower, np.asarray(box_upper, dtype=float)


def joint_position_limit(
    q: ArrayLike,
    qdot: ArrayLike,
    lower: ArrayLike,
    upper: ArrayLike,
    margin: float,
    dt: float,
    a_max: float | ArrayLike | None = None,
) -> Limited:
    """Cut the joint velocity components that would cross ``[lower + margin, upper - margin]``.

    Each component towards a bound is reduced so that ``q + qdot dt`` stays
    inside (0 on or beyond the bound); motion away from a bound is kept.

    Parameters
    ----------
    q, qdot : (n,) array
        Joint angles, rad, and velocities, rad/s.
    lower, upper : (n,) array
        Joint limits, rad.
    margin : float
        Distance kept from the limits, rad, >= 0.
    dt : float
        Cycle time, s, > 0.
    a_max : float or (n,) array, optional
        Deceleration available, rad/s^2. If given, the speed towards a bound
        is also capped at ``sqrt(2 a_max distance)`` so that the arm slows
        down in time instead of braking in one cycle at the bound.

    Returns
    -------
    Limited
        ``value`` (n,) and whether any component was cut.
    """
    qdot = np.asarray(qdot, dtype=float)
    q = np.asarray(q, dtype=float)
    lo, hi = _rate_bounds(q, np.asarray(lower) + margin, np.asarray(upper) - margin, dt, a_max)
    limited = np.minimum(np.maximum(qdot, lo), hi)
    return Limited(limited, bool((limited != qdot).any()))


def workspace_limit_twist(
    position: ArrayLike,
    twist: ArrayLike,
    min_height: float,
    box_lower: ArrayLike,
    box_upper: ArrayLike,
    dt: float | None = None,
) -> Limited:
    """Remove the linear twist components that would take the camera out of the region.

    The region is the box with its floor raised to ``min_height``. On or
    beyond a face the velocity component towards it is zeroed; motion back
    inside and the angular velocity (which does not move the camera origin)
    are kept.

    Parameters
    ----------
    position : (3,) array
        Camera origin in the base frame, m.
    twist : (6,) array
        ``[v; omega]``, world frame, v the velocity of the camera origin.
    min_height : float
        Lowest allowed camera z, m.
    box_lower, box_upper : (3,) array
        Axis-aligned box, m.
    dt : float, optional
        Cycle time, s. If given, components towards a face are also shortened
        so that ``position + v dt`` stays inside.

    Returns
    -------
    Limited
        ``value`` (6,) and whether any component was cut.
    """
    twist = np.asarray(twist, dtype=float)
    lower, upper = camera_region(min_height, box_lower, box_upper)
    lo, hi = _rate_bounds(np.asarray(position, dtype=float), lower, upper, dt)
    velocity = np.minimum(np.maximum(twist[:3], lo), hi)
    active = bool((velocity != twist[:3]).any())
    return Limited(np.concatenate([velocity, twist[3:]]) if active else twist, active)


def workspace_limit_joint_velocity(
    position: ArrayLike,
    linear_jacobian: ArrayLike,
    qdot: ArrayLike,
    dt: float,
    min_height: float,
    box_lower: ArrayLike,
    box_upper: ArrayLike,
) -> Limited:
    """Scale the joint velocity so that the predicted next camera position stays in the region.

    The final check on what is actually sent: the joint-space limits change
    the direction of the command, so the camera velocity ``J_v qdot`` may
    point out of the region even after :func:`workspace_limit_twist`. The
    prediction is ``position + J_v qdot dt``; as in :func:`workspace_limit_twist`
    motion back into the region is allowed.

    Parameters
    ----------
    position : (3,) array
        Camera origin, base frame, m.
    linear_jacobian : (3, n) array
        Linear rows of the camera Jacobian (world-aligned).
    qdot : (n,) array
        Joint velocity to be sent, rad/s.
    dt : float
        Cycle time, s, > 0.
    min_height : float
    box_lower, box_upper : (3,) array
        The region, as in :func:`workspace_limit_twist`.

    Returns
    -------
    Limited
        ``value`` (n,) (``qdot`` times a factor in [0, 1]) and whether it was scaled.
    """
    qdot = np.asarray(qdot, dtype=float)
    velocity = np.asarray(linear_jacobian, dtype=float) @ qdot
    lower, upper = camera_region(min_height, box_lower, box_upper)
    lo, hi = _rate_bounds(np.asarray(position, dtype=float), lower, upper, dt)
    # velocity > hi >= 0 or velocity < lo <= 0 implies velocity != 0.
    over = velocity > hi
    under = velocity < lo
    if not (over.any() or under.any()):
        return Limited(qdot, False)
    scale = min(np.min(hi[over] / velocity[over], initial=1.0), np.min(lo[under] / velocity[under], initial=1.0))
    return Limited(qdot * scale, True)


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
        Names of the limits that acted (``"joint_speed"``, ``"joint_acceleration"``, ``"joint_position"``).
    """
    speed = clamp_joint_speed(qdot, limits.joint_speed)
    acceleration = limit_joint_acceleration(speed.value, qdot_prev, limits.joint_acceleration, dt)
    position = joint_position_limit(
        q, acceleration.value, limits.joint_lower, limits.joint_upper, limits.joint_position_margin, dt,
        limits.joint_acceleration,
    )
    results = (("joint_speed", speed), ("joint_acceleration", acceleration), ("joint_position", position))
    return position.value, tuple(name for name, result in results if result.active)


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
    active: list[str] = []

    def record(name: str, result: Limited) -> FloatArray:
        if result.active:
            active.append(name)
        return result.value

    region = (limits.min_camera_height, limits.workspace_lower, limits.workspace_upper)
    twist = record("workspace", workspace_limit_twist(position, twist, *region, dt=dt))
    damping_sq = singularity_damping(jacobian, limits.singular_value_threshold, limits.damping_max)
    if damping_sq > 0.0:
        active.append("singularity")
    qdot = damped_least_squares(jacobian, twist, damping_sq)
    qdot, joint_active = limit_joint_velocity(limits, q, qdot, qdot_prev, dt)
    active.extend(joint_active)
    qdot = record(
        "workspace_prediction",
        workspace_limit_joint_velocity(position, np.asarray(jacobian)[:3], qdot, dt, *region),
    )
    return Command(qdot, damping_sq, tuple(active))
