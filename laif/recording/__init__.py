"""Recording the pipeline's Zenoh traffic to MCAP, replaying it, and re-running fusion offline.

- :mod:`laif.recording.writer`: the file layout (one channel per key, pydantic JSON schemas) and crash tolerance.
- :mod:`laif.recording.reader`: reading recordings, recovering truncated and damaged ones.
- :mod:`laif.recording.recorder`: ``laif record`` (Zenoh -> MCAP).
- :mod:`laif.recording.replay`: ``laif replay`` (MCAP -> Zenoh, with the recorded timing).
- :mod:`laif.recording.refuse`: ``laif refuse`` (fusion and DMP training on a recording, bit for bit).
- :mod:`laif.recording.frames`: camera frames (video, images) as CompressedImage recordings for the perception
  ``mcap`` source.

Every error is a :class:`~laif.recording.errors.RecordingError`.
"""

from laif.recording.errors import DamagedRecordingError, NotMcapError, RecordingError, RefuseError
from laif.recording.reader import ChannelInfo, McapFile, RecordedMessage
from laif.recording.writer import RecordingWriter

__all__ = ["ChannelInfo", "DamagedRecordingError", "McapFile", "NotMcapError", "RecordedMessage",
           "RecordingError", "RecordingWriter", "RefuseError"]
