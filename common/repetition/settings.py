"""What one repetition's fusion needs: :class:`RepetitionSettings` and the cameras it fuses (:class:`CameraMount`).

The fusion service's settings inherit these fields (they stay flat in its TOML
file: ``[camera_model]``, ``[phase]``, ``[end]``, ``max_observation_age_s``
...), and the offline study embeds them as they are, so the lab and every
offline figure run with one definition of each default.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from laif.common.covariance import CovarianceSettings
from laif.common.dmp import DMPConfig
from laif.common.geometry import FloatArray, quat_wxyz_to_matrix
from laif.common.phase import PhaseSettings
from laif.common.reference import PIVOT_M
from laif.common.repetition.end import RepetitionEndSettings
from laif.common.settings import ModelSettings


class CameraMount(BaseModel):
    """A camera whose observations are fused: on the robot (pose from the robot state) or fixed in the world."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9_.\-]+$")
    mount: Literal["robot", "fixed"] = "robot"
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)

    def fixed_pose(self) -> tuple[FloatArray, FloatArray]:
        """World-from-camera (position (3,), rotation (3, 3)) of a fixed camera."""
        return np.array(self.position_m), quat_wxyz_to_matrix(np.array(self.quat_wxyz))


class RepetitionSettings(BaseModel):
    """The tick grid, the noise model, the alignment, the end and the training of one repetition."""

    model_config = ConfigDict(extra="forbid")

    model: ModelSettings = Field(default_factory=ModelSettings)
    max_observation_age_s: float = Field(default=0.2, gt=0, description="Oldest observation fused at a tick.")
    camera_model: CovarianceSettings = Field(default_factory=CovarianceSettings)
    cameras: list[CameraMount] = Field(default_factory=lambda: [CameraMount(name="camera")], min_length=1)
    dmp: DMPConfig = Field(default_factory=DMPConfig)
    align: bool = Field(
        default=True,
        description="Fuse each repetition against the model at its estimated phase (a person never repeats at "
        "the same pace), end it from its data, and train on the reference phase; false: tick k "
        "against the model's tick k, ended by the operator or the model's duration.",
    )
    phase: PhaseSettings = Field(default_factory=PhaseSettings)
    motion_noise_m_s: float = Field(
        default=0.05,
        ge=0,
        description="How fast the hand may move unlike the model says (m/s): an observation fused a later tick "
        "is that much times its age less certain (0: as certain as at its capture).",
    )
    compensate_motion: bool = Field(
        default=True,
        description="A tick fuses the newest observation moved along the model by the model's motion since its "
        "capture (the person's deviation from the model changes slowly; the motion does not): an "
        "observation 70 ms old no longer lags the hand by its motion in 70 ms.",
    )
    end: RepetitionEndSettings = Field(default_factory=RepetitionEndSettings)
    scene_centre_m: tuple[float, float, float] = Field(
        default=PIVOT_M, description="The first repetition's prediction before the hand was seen (no model yet)."
    )
