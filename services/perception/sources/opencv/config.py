"""Settings of the OpenCV webcam source."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class OpenCVSourceConfig(BaseModel):
    """A camera through ``cv2.VideoCapture`` (device index or URL/pipeline string); it has no depth,
    so every observation's depth is missing. ``width``/``height``/``fps``/``fourcc`` are requests to the driver."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["opencv"] = "opencv"
    device: int | str = 0
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)
    fps: float | None = Field(default=None, gt=0)
    fourcc: str | None = Field(default=None, min_length=4, max_length=4, description='e.g. "MJPG"')
    read_timeout_s: float = Field(default=5.0, gt=0)

    def create(self) -> FrameSource:
        from laif.services.perception.sources.opencv.source import OpenCVSource

        return OpenCVSource(self)
