"""Frames recorded earlier in MCAP (``CompressedImage`` channels), replayed through the pipeline: ``type = "mcap"``."""

from laif.services.perception.sources.mcap.config import McapSourceConfig

__all__ = ["McapSourceConfig"]
