"""Camera backends, chosen by the ``source.type`` setting (one folder per backend: config + implementation).

Every backend config has a ``type`` literal and ``create()`` returning its
:class:`~.base.FrameSource`; the implementation module (and its camera
library) is imported only by ``create()``.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from laif.services.perception.sources.base import Frame, FrameSource, SimulatedDetection, SourceContext
from laif.services.perception.sources.mcap import McapSourceConfig
from laif.services.perception.sources.opencv import OpenCVSourceConfig
from laif.services.perception.sources.realsense import RealSenseSourceConfig
from laif.services.perception.sources.sim import SimSourceConfig
from laif.services.perception.sources.video import VideoSourceConfig
from laif.services.perception.sources.zed import ZedSourceConfig

SourceConfig = Annotated[
    SimSourceConfig
    | VideoSourceConfig
    | OpenCVSourceConfig
    | RealSenseSourceConfig
    | ZedSourceConfig
    | McapSourceConfig,
    Field(discriminator="type"),
]

__all__ = [
    "Frame",
    "FrameSource",
    "McapSourceConfig",
    "OpenCVSourceConfig",
    "RealSenseSourceConfig",
    "SimSourceConfig",
    "SimulatedDetection",
    "SourceConfig",
    "SourceContext",
    "VideoSourceConfig",
    "ZedSourceConfig",
]
