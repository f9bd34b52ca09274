"""The recording tools: recording the pipeline's Zenoh traffic to MCAP, replaying it, re-running fusion offline.

- :mod:`laif.recording.recorder`: ``laif record`` (Zenoh -> MCAP).
- :mod:`laif.recording.replay`: ``laif replay`` (MCAP -> Zenoh, with the recorded timing).
- :mod:`laif.recording.fuse`: ``laif fuse`` (fusion and DMP training on a recording, bit for bit).
- :mod:`laif.recording.frames`: camera frames (video, images) as CompressedImage recordings for the perception
  ``mcap`` source.

The file format itself is :mod:`laif.common.recording`; every error is one of its
:class:`~laif.common.recording.errors.RecordingError`.
"""
