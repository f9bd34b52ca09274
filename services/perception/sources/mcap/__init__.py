"""Frames recorded earlier in MCAP: ``type = "mcap"`` (not built yet)."""

from laif.services.perception.sources.mcap.config import McapSourceConfig

__all__ = ["McapSourceConfig"]
