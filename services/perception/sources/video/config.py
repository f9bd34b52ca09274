"""Settings of the video/image-folder source."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class VideoSourceConfig(BaseModel):
    """An RGB video file, one image, or a folder of images (sorted by name).

    ``depth``: a constant depth in metres for every pixel, or a 16-bit depth
    image (one image input) or a folder of them aligned to the colour frames
    (the i-th depth image, sorted by name, belongs to the i-th frame), in
    units of ``depth_scale_m`` (default millimetres; 0 = no depth); None: no depth.
    ``realtime`` paces the frames at ``fps`` (default: the video's rate, 30
    for images); otherwise frames come as fast as they are processed, none
    dropped. The capture stamp of a frame is when it is handed over.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["video"] = "video"
    path: Path
    depth: float | Path | None = None
    depth_scale_m: float = Field(default=0.001, gt=0)
    realtime: bool = False
    fps: float | None = Field(default=None, gt=0)
    loop: bool = False
    prefetch: int = Field(default=2, ge=0, le=64, description="Frames decoded ahead in a reader thread (0: inline).")

    def create(self) -> FrameSource:
        from laif.services.perception.sources.video.source import VideoSource

        return VideoSource(self)
