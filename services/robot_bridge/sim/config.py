"""Settings of the simulated UR5e (``[backend] type = "sim"``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SimBackendConfig(BaseModel):
    """A kinematic UR5e that integrates the commanded joint velocities under the ``speedJ`` acceleration.

    It starts at the bridge's start configuration, at rest.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"
    latency_cycles: int = Field(default=0, ge=0, le=100, description="Cycles before a command takes effect.")
    joint_noise_rad: float = Field(default=0.0, ge=0.0, le=0.01, description="Std of the joint-reading noise.")
    seed: int = Field(default=0, description="Seed of the joint-reading noise.")
    spin_s: float = Field(
        default=0.0002,
        ge=0.0,
        le=0.002,
        description="Busy-wait before each cycle deadline (sleep alone overshoots by up to a few 100 us).",
    )
