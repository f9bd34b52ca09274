"""Settings of the ZED source."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class ZedSourceConfig(BaseModel):
    """A ZED camera or an SVO recording through ``pyzed.sl`` (installed with the ZED SDK; imported only when
    chosen). The left image is rectified by the SDK, so its intrinsics have no distortion, and the depth
    measure is in that image's frame (aligned to it by construction).

    A live camera that stops delivering (``grab`` failing, e.g. a pulled cable) is left to the SDK's own
    recovery for ``timeout_s``, then closed and opened again until ``reconnect_s`` more have passed without
    a frame; then the source fails with an error naming the camera and the SDK's last error code.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["zed"] = "zed"
    resolution: Literal["HD2K", "HD1080", "HD720", "VGA"] = "HD720"
    fps: int = Field(default=30, gt=0)
    depth_mode: str = Field(default="NEURAL", description="sl.DEPTH_MODE name, e.g. NEURAL, ULTRA, QUALITY.")
    serial: int | None = None
    svo_path: Path | None = None
    timeout_s: float = Field(default=5.0, gt=0, description="No frame for this long: close and reopen the camera.")
    reconnect_s: float = Field(
        default=10.0, ge=0, description="Keep reopening this long after timeout_s, then fail (0: fail at once)."
    )

    def describe(self) -> str:
        """The camera as the messages name it."""
        where = f"svo={self.svo_path}" if self.svo_path is not None else f"serial={self.serial}"
        return f"zed {self.resolution}@{self.fps}, {where}"

    def create(self) -> FrameSource:
        from laif.services.perception.sources.zed.source import ZedSource

        return ZedSource(self)
