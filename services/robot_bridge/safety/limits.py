"""The robot bridge's ``limits`` section: :class:`SafetyLimits`, validated on construction, and the form the
compiled chain takes it in (:class:`LimitArrays`)."""

from __future__ import annotations

from functools import cached_property
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from laif.common.geometry import FloatArray
from laif.common.kernels import as_vector
from laif.common.messages import Joints6, Vec3
from laif.common.reference import MIN_CAMERA_HEIGHT_M, WORKSPACE_LOWER_M, WORKSPACE_UPPER_M
from laif.services.robot_bridge.kinematics import JOINT_LOWER, JOINT_SPEED_MAX, JOINT_UPPER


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
    min_camera_height_m: float = MIN_CAMERA_HEIGHT_M
    workspace_lower_m: Vec3 = WORKSPACE_LOWER_M
    workspace_upper_m: Vec3 = WORKSPACE_UPPER_M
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
        if not all(lo < hi for lo, hi in zip(self.workspace_lower_m, self.workspace_upper_m, strict=True)):
            raise ValueError(
                "workspace_upper_m must exceed workspace_lower_m on every axis, got "
                f"{self.workspace_lower_m} and {self.workspace_upper_m}"
            )
        if not self.workspace_lower_m[2] <= self.min_camera_height_m < self.workspace_upper_m[2]:
            raise ValueError(
                f"min_camera_height_m must be within the workspace z range, got {self.min_camera_height_m}"
            )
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
