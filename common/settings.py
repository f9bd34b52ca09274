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

    Fusion writes them into every model record (``model``), so the viewpoint
    rebuilds the Q(t) that fusion uses from the record alone.

    ``Q`` is the base plus, with ``rule = "consistent"``, the DMP fit's residual
    covariance ``Q_fit`` (SPEC section 2); the base is the paper's ``P`` of the
    previous repetition (``rule = "paper"``, or ``person_spread = "none"``), or
    the distribution of the next demonstration ``M + S``: the skill's
    uncertainty plus the person's spread (:mod:`laif.common.spread`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    tick_s: float = Field(default=0.002, gt=0)
    rule: Literal["paper", "consistent"] = "consistent"
    sigma0_m: float = Field(default=100.0, gt=0, description="First repetition: Q = sigma0^2 I.")
    residual_window_ticks: int = Field(default=125, ge=1)
    person_spread: Literal["estimated", "none"] = Field(
        default="estimated",
        description="'estimated': the prior of a repetition is the distribution of the next demonstration, the "
        "skill's uncertainty plus the person's spread estimated from the repetitions so far; 'none': "
        "the previous repetition's P (a person who never varies, as the paper assumes).",
    )
    spread_prior_m: float = Field(
        default=0.01,
        gt=0,
        description="The spread assumed before the repetitions show it (isotropic std): a "
        "person varies by centimetres, not millimetres.",
    )
    spread_prior_weight: float = Field(
        default=1.0, gt=0, description="How many repetitions' worth that assumption weighs."
    )
    spread_smoothing_s: float = Field(
        default=0.25, ge=0, description="Half-width, in reference seconds, of the spread's smoothing along the phase."
    )
    spread_floor_m: float = Field(default=0.001, gt=0, description="The smallest spread in any direction.")
    spread_grid_s: float = Field(
        default=0.02, gt=0, description="Step, in reference seconds, of the phase grid the spread lives on."
    )

    @property
    def estimates_spread(self) -> bool:
        """Whether the next repetition's prior is ``M + S`` (the person's spread estimated)."""
        return self.person_spread == "estimated" and self.rule == "consistent"
