"""Settings of the Intel RealSense source."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class RealSenseSourceConfig(BaseModel):
    """A RealSense camera (``pip install pyrealsense2``, imported only when chosen): colour and depth streams,
    the depth aligned to the colour image; intrinsics from the device unless ``perception.intrinsics`` is set.

    A camera that delivers no frame for ``timeout_s`` (a pulled cable) has its pipeline stopped and started
    again until ``reconnect_s`` more have passed without a frame; then the source fails with an error naming
    the camera and librealsense's last error.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["realsense"] = "realsense"
    serial: str | None = None
    width: int = Field(default=1280, gt=0)
    height: int = Field(default=720, gt=0)
    fps: int = Field(default=30, gt=0)
    timeout_s: float = Field(default=5.0, gt=0, description="wait_for_frames timeout; then restart the pipeline.")
    reconnect_s: float = Field(
        default=10.0, ge=0, description="Keep restarting this long after timeout_s, then fail (0: fail at once)."
    )

    def describe(self) -> str:
        """The camera as the messages name it."""
        return f"realsense serial={self.serial!r}, {self.width}x{self.height}@{self.fps}"

    def create(self) -> FrameSource:
        from laif.services.perception.sources.realsense.source import RealSenseSource

        return RealSenseSource(self)
