"""The LAIF recording format: MCAP with one channel per key and each message's pydantic JSON schema.

- :mod:`laif.common.recording.writer`: the file layout and crash tolerance.
- :mod:`laif.common.recording.reader`: reading recordings, recovering truncated and damaged ones.

Both the tools (``laif record``, ``laif replay``, ``laif fuse``) and the
services (perception's ``mcap`` source) read and write it, so it is a common
module. Every error is a :class:`~laif.common.recording.errors.RecordingError`.
"""

from laif.common.recording.errors import DamagedRecordingError, NotMcapError, RecordingError
from laif.common.recording.reader import ChannelInfo, McapFile, RecordedMessage
from laif.common.recording.writer import RecordingWriter

__all__ = [
    "ChannelInfo",
    "DamagedRecordingError",
    "McapFile",
    "NotMcapError",
    "RecordedMessage",
    "RecordingError",
    "RecordingWriter",
]
