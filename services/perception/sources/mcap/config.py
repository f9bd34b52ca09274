"""Settings of the MCAP replay source (reserved: replaying recorded frames belongs to the recording issue)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict

from laif.common.errors import SettingsError

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource


class SourceNotImplemented(SettingsError, NotImplementedError):
    """A configured source backend that does not exist yet."""


class McapSourceConfig(BaseModel):
    """Camera frames replayed from an MCAP recording (not implemented: see :meth:`create`)."""

    model_config = ConfigDict(extra="forbid")

    type: Literal["mcap"] = "mcap"
    path: Path
    topic: str | None = None

    def create(self) -> FrameSource:
        raise SourceNotImplemented(
            "setting perception.source.type = 'mcap': replaying camera frames from MCAP is not implemented. "
            "It belongs to the recording issue (MCAP recording and replay of the pipeline's topics, SPEC "
            "section 4), which defines how frames are recorded; until then, replay the recorded fingertip "
            "observations instead, or use type = 'video' on exported frames"
        )
