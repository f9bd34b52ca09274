"""Settings sections shared by several services (each service's TOML file embeds them)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from laif.common.covariance import CovarianceSettings
from laif.common.dmp import DMPConfig


class CameraModelSettings(BaseModel):
    """The measurement noise model (SPEC section 2); the intrinsics come with each observation."""

    model_config = ConfigDict(extra="forbid")

    sigma_u_px: float = Field(default=40.0, gt=0)
    sigma_v_px: float = Field(default=40.0, gt=0)
    sigma_depth_m: float = Field(default=0.3, gt=0)
    model: Literal["ray", "diagonal"] = "ray"
    occlusion_factor: float = Field(default=2.0, ge=1.0)
    depth_min_m: float = Field(default=0.2, gt=0)
    depth_max_m: float = Field(default=20.0, gt=0)
    missing_depth_ray_sigma_m: float = Field(
        default=float("inf"), gt=0,
        description="Std along the ray of an observation without depth: inf gives it no information there; "
                    "a finite value pulls weakly towards the prediction's depth.")

    def covariance_settings(self) -> CovarianceSettings:
        return CovarianceSettings(**self.model_dump())


class ModelSettings(BaseModel):
    """How a repetition's model covariance is built from the stored previous repetition.

    Fusion and viewpoint must agree on these: the viewpoint service rebuilds
    the Q(t) that fusion uses.
    """

    model_config = ConfigDict(extra="forbid")

    tick_s: float = Field(default=0.002, gt=0)
    rule: Literal["paper", "consistent"] = "consistent"
    sigma0_m: float = Field(default=100.0, gt=0, description="First repetition: Q = sigma0^2 I.")
    residual_window_ticks: int = Field(default=125, ge=1)


class DmpSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    n_kernels: int = Field(default=100, ge=2)
    alpha: float = Field(default=20.0, gt=0)
    beta: float = Field(default=0.8, gt=0)
    phase: Literal["linear", "exponential"] = "linear"

    def config(self) -> DMPConfig:
        return DMPConfig(**self.model_dump())
