"""Copying a recording message by message: ``laif record repair`` and ``laif record export-foxglove``."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile, RecordedMessage
from laif.common.recording.writer import RecordingWriter


def copy_recording(
    source: Path | str, output: Path | str, each: Callable[[RecordedMessage, RecordingWriter], None] | None = None
) -> dict[str, Any]:
    """Copy everything readable of ``source`` into a complete MCAP ``output``.

    Channels, messages (with their log and publish times), metadata records
    and attachments are copied as they are; ``each(message, writer)`` is
    called after each message is copied, to add messages of its own.
    Returns ``{"messages": copied, "problems": [damage found in source]}``.
    """
    if Path(source).resolve() == Path(output).resolve():
        raise RecordingError("the copy is a new file: give another output path")
    copied = 0
    with McapFile(source) as file, RecordingWriter(output) as writer:
        channels: set[int] = set()
        for message in file.messages():
            channel = message.channel
            if channel.id not in channels:
                writer.copy_channel(
                    channel.topic,
                    channel.message_encoding,
                    channel.schema_name,
                    channel.schema_encoding,
                    channel.schema_data,
                    channel.metadata,
                )
                channels.add(channel.id)
            writer.write(channel.topic, message.data, message.log_time_ns, message.publish_time_ns)
            copied += 1
            if each is not None:
                each(message, writer)
        for name, values in file.metadata:
            writer.add_metadata(name, values)
        for attachment in file.attachments:
            writer.add_attachment(attachment.name, attachment.data, attachment.media_type, attachment.log_time)
        problems = list(file.problems)
    return {"messages": copied, "problems": problems}
