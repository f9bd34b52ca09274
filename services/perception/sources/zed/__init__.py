"""Stereolabs ZED through pyzed (the ZED SDK, not on PyPI): ``type = "zed"``."""

from laif.services.perception.sources.zed.config import ZedSourceConfig

__all__ = ["ZedSourceConfig"]
