"""Recordings that open as a scene: the Foxglove channels of :mod:`laif.viz.scene` inside a LAIF recording.

Two ways to get them, with the same bytes for the same messages:

- live, by the recorder (``laif record --foxglove``, the demo's recordings):
  :class:`SceneChannels` is fed every message the recorder writes;
- afterwards, ``laif record export-foxglove IN -o OUT``
  (:func:`export_foxglove`): a copy of ``IN`` with every channel, message,
  metadata record and attachment as they were, plus the scene channels.

The raw ``laif/...`` channels are never changed, so ``laif fuse`` and
``laif replay`` read an exported file exactly as the original. The scene's
channels are marked ``laif.kind = viz``: replay does not republish them and
the LAIF reader does not decode them as LAIF messages. Their log time is the
log time of the message that produced them, so Foxglove plays them in step
with the raw channels; their publish time is the data's stamp.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from laif.common.messages import Message
from laif.common.recording.copy import copy_recording
from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile, RecordedMessage
from laif.common.recording.writer import RecordingWriter
from laif.viz.scene import Scene, SceneSettings, message_encoding, schema_of
from laif.viz.topics import VizTopic

VIZ_KIND = "viz"


class SceneChannels:
    """Writes the scene of a cell's messages into an open :class:`RecordingWriter`.

    ``camera``: the camera whose observations are drawn (None: every camera's,
    right for the usual single eye-in-hand camera).
    """

    def __init__(
        self, writer: RecordingWriter, settings: SceneSettings | None = None, camera: str | None = None
    ) -> None:
        self.writer = writer
        self.scene = Scene(settings)
        self.camera = camera
        self.written = 0
        self._registered: set[VizTopic] = set()

    def add(self, key: str, message: Message, log_time_ns: int) -> None:
        """Draw one message recorded on ``key`` (the scene channels it produces are written at once)."""
        if self.camera is not None and "/perception/" in key and f"/perception/{self.camera}/" not in key:
            return
        for out in self.scene.on_message(message):
            if out.topic not in self._registered:
                schema = schema_of(out.topic)
                self.writer.copy_channel(
                    out.topic.topic,
                    message_encoding(out.topic),
                    schema.name,
                    schema.encoding,
                    schema.data,
                    {"laif.kind": VIZ_KIND},
                )
                self._registered.add(out.topic)
            self.writer.write(out.topic.topic, out.data, log_time_ns, out.stamp_ns)
            self.written += 1


def export_foxglove(
    source: Path | str, output: Path | str, settings: SceneSettings | None = None, camera: str | None = None
) -> dict[str, Any]:
    """Copy ``source`` into ``output`` with the scene channels added; returns the counts.

    A recording that already has scene channels (recorded with ``--foxglove``)
    is refused: its scene would be there twice.
    """
    with McapFile(source) as file:
        drawn = [c.topic for c in file.channels.values() if c.kind == VIZ_KIND]
    if drawn:
        raise RecordingError(f"{source} already has the Foxglove scene ({', '.join(sorted(drawn))}): open it as it is")
    scene: SceneChannels | None = None

    def draw(message: RecordedMessage, writer: RecordingWriter) -> None:
        nonlocal scene
        if scene is None:
            scene = SceneChannels(writer, settings, camera)
        if not scene.scene.draws(message.channel.model):
            return  # robot commands, statuses, ...: copied, never decoded
        try:
            decoded = message.decode()
        except Exception:  # noqa: BLE001 - the copy keeps it; the scene just skips what does not decode
            return
        scene.add(message.topic, decoded, message.log_time_ns)

    result = copy_recording(source, output, draw)
    result["scene_messages"] = scene.written if scene is not None else 0
    return result
