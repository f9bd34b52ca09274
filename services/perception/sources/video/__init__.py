"""Video files and image folders (optional aligned depth): ``type = "video"``."""

from laif.services.perception.sources.video.config import VideoSourceConfig

__all__ = ["VideoSourceConfig"]
