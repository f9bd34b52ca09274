"""Settings of the ZED source."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class ZedSourceConfig(BaseModel):
    """A ZED camera or an SVO recording through ``pyzed.sl`` (installed with the ZED SDK; imported only when
    chosen). The left image is rectified by the SDK, so its intrinsics have no distortion."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["zed"] = "zed"
    resolution: Literal["HD2K", "HD1080", "HD720", "VGA"] = "HD720"
    fps: int = Field(default=30, gt=0)
    depth_mode: str = Field(default="NEURAL", description="sl.DEPTH_MODE name, e.g. NEURAL, ULTRA, QUALITY.")
    serial: int | None = None
    svo_path: Path | None = None

    def create(self) -> FrameSource:
        from laif.services.perception.sources.zed.source import ZedSource

        return ZedSource(self)
