"""Settings of a real UR5e over RTDE (``[backend] type = "ur_rtde"``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class URRTDEBackendConfig(BaseModel):
    """Connection to a UR e-series controller through ur_rtde.

    The RTDE frequency is the loop's (``loop.period_s``: 0.002 s = 500 Hz on
    e-series, 0.008 s on CB3).
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["ur_rtde"]
    host: str = Field(min_length=1, description="IP address or host name of the robot controller.")
    reconnect_attempts: int = Field(default=3, ge=0, description="Reconnects tried after a lost connection.")
    reconnect_delay_s: float = Field(default=0.5, ge=0.0, description="Pause before each reconnect attempt.")
    max_stale_reading_s: float = Field(
        default=0.05,
        gt=0.0,
        description="A robot state whose controller timestamp has not advanced for this long counts as a lost "
        "connection.",
    )
    watchdog_min_frequency_hz: float | None = Field(
        default=10.0,
        gt=0.0,
        description="The control script stops the robot if the loop kicks it less often (None: no watchdog).",
    )
