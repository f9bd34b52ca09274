"""Settings of the Intel RealSense source."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class RealSenseSourceConfig(BaseModel):
    """A RealSense camera (``pip install pyrealsense2``, imported only when chosen): colour and depth streams,
    the depth aligned to the colour image; intrinsics from the device unless ``perception.intrinsics`` is set."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["realsense"] = "realsense"
    serial: str | None = None
    width: int = Field(default=1280, gt=0)
    height: int = Field(default=720, gt=0)
    fps: int = Field(default=30, gt=0)
    timeout_s: float = Field(default=5.0, gt=0)

    def create(self) -> FrameSource:
        from laif.services.perception.sources.realsense.source import RealSenseSource

        return RealSenseSource(self)
