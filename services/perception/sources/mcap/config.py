"""Settings of the MCAP replay source: camera frames recorded earlier, replayed through the same pipeline."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class McapSourceConfig(BaseModel):
    """Colour (and optional depth) frames from a recording, as Foxglove ``CompressedImage``-shaped messages.

    ``topic`` is the channel of the colour frames (default: the recording's
    ``laif/<cell>/perception/<camera>/image`` channel of this camera, else the
    only ``.../image`` channel, else a ``.../preview`` channel -- annotated and
    downscaled, so detections on it are poorer). ``depth_topic`` is an aligned
    16-bit depth channel in units of ``depth_scale_m`` (default: the sibling
    ``.../depth`` channel if the recording has one); without one, ``depth``
    is a constant depth in metres or None (no depth).
    Frames keep their recorded capture stamps (``restamp``: stamped when
    handed over instead); ``realtime`` paces them as recorded (``speed``
    times faster); ``loop`` starts over at the end (recorded stamps then
    continue after the last one). See :mod:`laif.recording.frames` for how to
    record frames (``laif record frames VIDEO -o frames.mcap``).
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["mcap"] = "mcap"
    path: Path
    topic: str | None = None
    depth_topic: str | None = None
    depth_scale_m: float = Field(default=0.001, gt=0)
    depth: float | None = Field(default=None, gt=0)
    realtime: bool = False
    speed: float = Field(default=1.0, gt=0)
    loop: bool = False
    restamp: bool = False

    def create(self) -> FrameSource:
        from laif.services.perception.sources.mcap.source import McapSource

        return McapSource(self)
