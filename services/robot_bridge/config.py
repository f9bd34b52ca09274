"""Settings of the robot bridge (``laif robot-bridge --config FILE.toml``) and the backend registry.

Sections: ``[backend]`` (chosen by ``type``: ``"sim"`` or ``"ur_rtde"``),
``[loop]``, ``[limits]`` (the fields of
:class:`~laif.services.robot_bridge.safety.SafetyLimits`), ``[hand_eye]``,
``[kinematics]`` (the arm's factory calibration); ``read_only`` (a dry run).
Environment variables override the file, e.g.
``LAIF_ROBOT_BRIDGE__LIMITS__JOINT_SPEED_RAD_S=0.5``,
``LAIF_ROBOT_BRIDGE__BACKEND__TYPE=sim`` or ``LAIF_ROBOT_BRIDGE__READ_ONLY=true``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Self

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationInfo, field_validator, model_validator

from laif.common import keys
from laif.common.messages import Joints6, QuatWxyz, Vec3
from laif.common.reference import REFERENCE_STARTS
from laif.common.service import ServiceSettings
from laif.common.stamps import DEFAULT_MAX_STAMP_OFFSET_S
from laif.services.robot_bridge.backend import RobotBackend
from laif.services.robot_bridge.calibration import CalibrationError, KinematicCalibration
from laif.services.robot_bridge.kinematics import DEFAULT_HAND_EYE_TRANSLATION, NOMINAL_DH, DHParameters
from laif.services.robot_bridge.safety import SafetyLimits
from laif.services.robot_bridge.sim.config import SimBackendConfig
from laif.services.robot_bridge.ur_rtde.config import URRTDEBackendConfig

SERVICE_NAME = keys.Service.ROBOT_BRIDGE

BackendConfig = Annotated[SimBackendConfig | URRTDEBackendConfig, Field(discriminator="type")]


class LoopSettings(BaseModel):
    """Timing of the control loop."""

    model_config = ConfigDict(extra="forbid")

    period_s: float = Field(default=0.002, gt=0.0, le=0.1, description="Control period (500 Hz).")
    state_rate_hz: float = Field(
        default=500.0, gt=0.0, description="Robot-state publication rate (every n-th cycle, n rounded)."
    )
    command_timeout_s: float = Field(
        default=0.1, gt=0.0, description="Age at which a twist is stale and the watchdog ramps to rest."
    )
    max_stamp_offset_s: float = Field(
        default=DEFAULT_MAX_STAMP_OFFSET_S,
        gt=0.0,
        le=60.0,
        description=(
            "A twist or command stamped further than this from this host's clock (past or future) is refused "
            "and counted. The lab's clocks are synchronised (chrony, about 1 ms apart); keep this well above "
            "the measured offset plus the network delay."
        ),
    )
    speedj_acceleration_rad_s2: float = Field(
        default=10.0,
        gt=0.0,
        le=40.0,
        description=(
            "speedJ acceleration (leading axis). The loop itself limits the command to "
            "limits.joint_acceleration_rad_s2; this larger value lets the robot track that command, so the final "
            "joint-position and workspace cuts act within a cycle instead of being smoothed into an overshoot."
        ),
    )
    statistics_window_s: float = Field(
        default=60.0, gt=0.0, description="Span of the timing percentiles in the status."
    )
    realtime_priority: int | None = Field(
        default=None, ge=1, le=99, description="SCHED_FIFO priority of the loop thread (needs privileges)."
    )
    cpu_affinity: list[int] | None = Field(default=None, description="CPUs the loop thread may run on.")

    @model_validator(mode="after")
    def _state_rate_within_loop_rate(self) -> Self:
        if self.state_rate_hz * self.period_s > 1.0 + 1e-9:
            raise ValueError(f"state_rate_hz {self.state_rate_hz} exceeds the loop rate {1.0 / self.period_s:g} Hz")
        return self

    @property
    def state_decimation(self) -> int:
        """Publish the state every this many cycles."""
        return max(1, round(1.0 / (self.state_rate_hz * self.period_s)))


class HandEyeSettings(BaseModel):
    """Flange-from-camera transform (the eye-in-hand calibration)."""

    model_config = ConfigDict(extra="forbid")

    translation_m: Vec3 = DEFAULT_HAND_EYE_TRANSLATION
    quat_wxyz: QuatWxyz = (1.0, 0.0, 0.0, 0.0)


class KinematicsSettings(BaseModel):
    """The arm's DH table: the nominal UR5e's, or its factory calibration from a file."""

    model_config = ConfigDict(extra="forbid")

    calibration_file: Path | None = Field(
        default=None,
        description=(
            "The arm's factory calibration, as `laif robot-bridge calibration --host ROBOT -o FILE` writes it "
            "(a relative path is relative to the working directory). None: the nominal UR5e DH table."
        ),
    )
    _calibration: KinematicCalibration | None = PrivateAttr(default=None)

    @field_validator("calibration_file")
    @classmethod
    def _a_readable_calibration(cls, path: Path | None) -> Path | None:
        if path is not None:
            try:
                KinematicCalibration.load(path)
            except CalibrationError as exc:
                raise ValueError(str(exc)) from None
        return path

    @model_validator(mode="after")
    def _load_the_calibration(self) -> Self:
        if self.calibration_file is not None:
            self._calibration = KinematicCalibration.load(self.calibration_file)
        return self

    @property
    def calibration(self) -> KinematicCalibration | None:
        """The loaded calibration file, or ``None`` (nominal kinematics)."""
        return self._calibration

    def dh(self) -> DHParameters:
        """The DH table the bridge's kinematics use."""
        return NOMINAL_DH if self._calibration is None else self._calibration.dh()


class RobotBridgeSettings(ServiceSettings):
    """Everything the robot bridge reads from its TOML file and environment."""

    read_only: bool = Field(
        default=False,
        description=(
            "A dry run: read the robot and publish its states as usual, compute the joint velocities the loop "
            "would command (same twist path and safety chain) and publish them in the state, but never command "
            "the robot: ur_rtde opens only its receive interface, and move_to is refused."
        ),
    )
    backend: BackendConfig = Field(default_factory=SimBackendConfig)
    loop: LoopSettings = Field(default_factory=LoopSettings)
    limits: SafetyLimits = Field(default_factory=SafetyLimits)
    hand_eye: HandEyeSettings = Field(default_factory=HandEyeSettings)
    kinematics: KinematicsSettings = Field(default_factory=KinematicsSettings)
    start_joint_positions_rad: Joints6 = Field(
        default=REFERENCE_STARTS[0],
        description="Where the simulator starts, and the target of a move_to without joint positions.",
    )

    @field_validator("limits", mode="before")
    @classmethod
    def _timeout_lives_in_loop(cls, value: Any) -> Any:
        if isinstance(value, dict) and "command_timeout_s" in value:
            raise ValueError("set the watchdog timeout as loop.command_timeout_s, not limits.command_timeout_s")
        return value

    @field_validator("limits")
    @classmethod
    def _limits_agree_with_the_loop(cls, limits: SafetyLimits, info: ValidationInfo) -> SafetyLimits:
        loop: LoopSettings | None = info.data.get("loop")
        if loop is None:  # the loop section failed and is reported itself
            return limits
        if loop.speedj_acceleration_rad_s2 < limits.joint_acceleration_rad_s2:
            raise ValueError(
                f"joint_acceleration_rad_s2 {limits.joint_acceleration_rad_s2} exceeds "
                f"loop.speedj_acceleration_rad_s2 {loop.speedj_acceleration_rad_s2}: the robot would lag "
                "behind the loop's command"
            )
        # One watchdog timeout: the loop's, copied into the limits the safety layer sees.
        return SafetyLimits.model_validate({**limits.model_dump(), "command_timeout_s": loop.command_timeout_s})

    @field_validator("start_joint_positions_rad")
    @classmethod
    def _start_within_limits(cls, start: Joints6, info: ValidationInfo) -> Joints6:
        limits: SafetyLimits = info.data.get("limits", SafetyLimits())
        margin = limits.joint_position_margin_rad
        if not all(
            lo + margin <= q <= hi - margin
            for lo, q, hi in zip(limits.joint_lower_rad, start, limits.joint_upper_rad, strict=True)
        ):
            raise ValueError("must lie within the joint limits minus limits.joint_position_margin_rad")
        return start


def make_backend(settings: RobotBridgeSettings) -> RobotBackend:
    """The backend chosen by ``settings.backend.type``; its implementation is imported only when chosen."""
    config = settings.backend
    if isinstance(config, SimBackendConfig):
        from laif.services.robot_bridge.sim.backend import SimBackend

        return SimBackend(
            config, settings.start_joint_positions_rad, settings.loop.period_s, read_only=settings.read_only
        )
    from laif.services.robot_bridge.ur_rtde.backend import URRTDEBackend

    return URRTDEBackend(config, settings.loop.period_s, read_only=settings.read_only)
