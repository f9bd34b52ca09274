"""The limit chain of :mod:`laif.services.robot_bridge.safety` (its docstring gives the order and why): one
compiled call per cycle, compiled at import for the types of :class:`~.limits.LimitArrays`."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import typeof
from numba.types import float64
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray
from laif.common.kernels import MATRIX, VECTOR, as_vector, compiled, compiled_for
from laif.common.workspace import Limited, rate_bounds, workspace_limit_twist
from laif.services.robot_bridge.safety.joints import clamp_joint_speed, joint_position_limit, limit_joint_acceleration
from laif.services.robot_bridge.safety.limits import LimitArrays, SafetyLimits
from laif.services.robot_bridge.safety.linalg import (
    capped_smallest_singular_value,
    damped_least_squares,
    singularity_damping,
)
from laif.services.robot_bridge.safety.prediction import workspace_limit_joint_velocity

#: Names of the limits of :func:`limit_joint_velocity`, in pipeline order.
JOINT_LIMIT_NAMES = ("joint_speed", "joint_acceleration", "joint_position")
#: Names of the limits of :func:`limit_command`, in pipeline order.
LIMIT_NAMES = ("workspace", "singularity", *JOINT_LIMIT_NAMES, "workspace_prediction")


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


#: The numba type of the chain's limits argument, for the signatures compiled at import.
_LIMITS = typeof(SafetyLimits().arrays)


@compiled
def _scale_into(qdot: FloatArray, lo: FloatArray, hi: FloatArray) -> Limited:
    """``qdot`` (n,) times the largest factor in [0, 1] that puts it within ``[lo, hi]`` (lo <= 0 <= hi)."""
    scale = 1.0
    for v, v_lo, v_hi in zip(qdot, lo, hi):  # noqa: B905 - numba's zip takes no strict; all three are (n,)
        if v > v_hi:
            scale = min(scale, v_hi / v)
        elif v < v_lo:
            scale = min(scale, v_lo / v)
    if scale == 1.0:
        return Limited(qdot.copy(), False)
    return Limited(qdot * scale, True)


@compiled_for((_LIMITS, VECTOR, VECTOR, VECTOR, float64))
def _limit_joint_velocity(
    limits: LimitArrays, q: FloatArray, qdot: FloatArray, qdot_prev: FloatArray, dt: float
) -> tuple[FloatArray, tuple[bool, bool, bool]]:
    speed = clamp_joint_speed(qdot, limits.joint_speed_rad_s)
    acceleration = limit_joint_acceleration(speed.value, qdot_prev, limits.joint_acceleration_rad_s2, dt)
    position = joint_position_limit(
        q,
        acceleration.value,
        limits.joint_lower_rad,
        limits.joint_upper_rad,
        limits.joint_position_margin_rad,
        dt,
        limits.joint_acceleration_rad_s2,
    )
    return position.value, (speed.active, acceleration.active, position.active)


@compiled_for((_LIMITS, VECTOR, VECTOR, MATRIX, VECTOR, VECTOR, float64))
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
    workspace = workspace_limit_twist(
        position,
        twist,
        limits.min_camera_height_m,
        limits.workspace_lower_m,
        limits.workspace_upper_m,
        dt,
        limits.workspace_deceleration_m_s2,
        horizon,
    )
    threshold = limits.singular_value_threshold
    damping_sq = singularity_damping(capped_smallest_singular_value(jacobian, threshold), threshold, limits.damping_max)
    qdot = damped_least_squares(jacobian, workspace.value, damping_sq)
    qdot, (speed, acceleration, joint_position) = _limit_joint_velocity(limits, q, qdot, qdot_prev, dt)
    joint_lo, joint_hi = rate_bounds(
        q,
        limits.joint_lower_rad + limits.joint_position_margin_rad,
        limits.joint_upper_rad - limits.joint_position_margin_rad,
        dt,
        limits.joint_acceleration_rad_s2,
    )
    joint_lo = np.maximum(joint_lo, -limits.joint_speed_rad_s)
    joint_hi = np.minimum(joint_hi, limits.joint_speed_rad_s)
    # A joint held at its position limit must stay out of the correction, or the scale below would stop the arm.
    movable = ((joint_lo < 0.0) & (joint_hi > 0.0)).astype(np.float64)
    prediction = workspace_limit_joint_velocity(
        position,
        jacobian,
        qdot,
        dt,
        limits.min_camera_height_m,
        limits.workspace_lower_m,
        limits.workspace_upper_m,
        horizon,
        limits.workspace_deceleration_m_s2,
        damping_sq,
        movable,
    )
    # The correction may speed up a joint; the uniform scale back keeps the workspace bound (it only shrinks it).
    joints = _scale_into(prediction.value, joint_lo, joint_hi)
    return (
        joints.value,
        damping_sq,
        (workspace.active, damping_sq > 0.0, speed, acceleration, joint_position, prediction.active or joints.active),
    )


def _active(names: tuple[str, ...], flags: tuple[bool, ...]) -> tuple[str, ...]:
    return tuple(name for name, flag in zip(names, flags, strict=True) if flag)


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
    qdot, damping_sq, flags = _limit_command(
        limits.arrays,
        as_vector(q),
        as_vector(position),
        as_vector(jacobian),
        as_vector(twist),
        as_vector(qdot_prev),
        float(dt),
    )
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
