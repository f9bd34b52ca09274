"""Intel RealSense through pyrealsense2, depth aligned to colour: ``type = "realsense"``."""

from laif.services.perception.sources.realsense.config import RealSenseSourceConfig

__all__ = ["RealSenseSourceConfig"]
