"""Settings sections shared by several services (each service's TOML file embeds them).

The noise model (:class:`~laif.common.covariance.CovarianceSettings`), the DMP options
(:class:`~laif.common.dmp.DMPConfig`) and the control law (:class:`~laif.common.viewpoint.ViewpointSettings`)
are defined beside their maths and embedded as they are.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class ModelSettings(BaseModel):
    """How a repetition's model covariance is built from the stored previous repetition.

    Fusion and viewpoint must agree on these: the viewpoint service rebuilds
    the Q(t) that fusion uses.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    tick_s: float = Field(default=0.002, gt=0)
    rule: Literal["paper", "consistent"] = "consistent"
    sigma0_m: float = Field(default=100.0, gt=0, description="First repetition: Q = sigma0^2 I.")
    residual_window_ticks: int = Field(default=125, ge=1)

