"""The MCAP format's exceptions: every one is a :class:`RecordingError` (a :class:`~laif.common.errors.LaifError`)."""

from __future__ import annotations

from laif.common.errors import LaifError


class RecordingError(LaifError):
    """Base of every error of ``laif record``, ``laif replay`` and ``laif fuse``."""


class NotMcapError(RecordingError):
    """The file is not an MCAP file at all (empty, or no MCAP magic at its start)."""


class DamagedRecordingError(RecordingError):
    """A recording that is truncated or has corrupt records, opened with ``strict=True``.

    ``problems`` says what is wrong (byte offsets included); what could be
    recovered is still readable by opening the file without ``strict``.
    """

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = list(problems)
        super().__init__(f"{path}: damaged recording: " + "; ".join(self.problems))
