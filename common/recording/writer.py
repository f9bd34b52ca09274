"""Writing LAIF recordings: MCAP with one channel per key and each message's pydantic JSON schema.

Layout of a recording (what :class:`RecordingWriter` writes and
:mod:`laif.common.recording.reader` expects):

- One MCAP channel per concrete Zenoh key (``laif/sim/robot/state``,
  ``laif/sim/perception/cam0/fingertip``, ...): the channel's topic *is* the key.
  Message encoding ``json``: each message's data is the payload exactly as it
  travelled on Zenoh (:meth:`~laif.common.messages.Message.encode`).
- One schema per message model, encoding ``jsonschema``, data pydantic's
  ``model_json_schema()``, name ``laif.<Model>`` -- except
  :class:`~laif.common.messages.CompressedImage`, named
  ``foxglove.CompressedImage`` so Foxglove's image panel shows it. Keys that
  are not in :data:`laif.common.keys.TOPICS` get schemaless ``json`` channels.
- ``log_time`` is when the recorder received the message, ``publish_time``
  the message's capture stamp ``stamp_ns`` (both ns since the UNIX epoch).
- Channel metadata ``laif.kind`` is ``publish`` for published streams and
  ``reply`` for query replies the recorder fetched itself (service statuses,
  stored models); replay republishes only ``publish`` channels.
- Chunked (1 MiB by default) and compressed (zstd by default, or lz4), with
  the full MCAP index and summary when the recording is closed.

Crash tolerance: the file is written without a user-space buffer, the open
chunk is closed at least every ``flush_interval_s`` (a chunk is the unit that
survives a crash), and every channel definition is also written as a small
``laif.channel`` metadata record outside the chunks, so a lost chunk loses
only its own messages. After a SIGKILL the file has no summary and no footer;
:class:`laif.common.recording.reader.McapFile` reads it linearly and returns every
message of every complete chunk (``laif record info FILE`` shows what was
recovered, ``laif record repair FILE -o OUT`` rewrites it as a complete MCAP).
"""

from __future__ import annotations

import io
import itertools
import json
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, Literal, NamedTuple

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

import laif
from laif.common.messages import CompressedImage, Message
from laif.common.recording.errors import RecordingError

PROFILE = ""  # no MCAP profile: JSON channels with JSON schemas are understood as they are
LIBRARY = f"laif-record/{laif.__version__}"
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
CHANNEL_METADATA = "laif.channel"
Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


#: A message record's head: opcode, record length, channel id, sequence, log time, publish time (MCAP spec).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8


class _PackedMessageIndex(MessageIndex):
    """mcap's message index record, its (log time, offset) pairs written with one pack (the same bytes)."""

    def write(self, stream: Any) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(struct.pack(f"<{2 * len(self.records)}Q", *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class _ChunkAccess(NamedTuple):
    """What :meth:`RecordingWriter.write` appends to directly (the mcap writer's open chunk and statistics)."""

    chunk: Any
    statistics: Any
    finalize: Callable[[], None]
    chunk_size: int


def _chunk_access(writer: Writer) -> _ChunkAccess | None:
    """The mcap writer's internals the fast message path needs, or None where this mcap version differs.

    mcap's ``add_message`` builds a record object and writes it field by field (about 10 us a message, half
    the recorder's budget at 50k msg/s); appending the record's bytes to the open chunk with one
    ``struct.pack`` writes the same bytes (tests/test_recording.py compares the files byte for byte).
    """
    try:
        chunk = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        statistics = writer._Writer__statistics  # type: ignore[attr-defined]
        finalize = writer._Writer__finalize_chunk  # type: ignore[attr-defined]
        chunk_size = writer._Writer__chunk_size  # type: ignore[attr-defined]
        ok = (
            chunk is not None
            and isinstance(chunk.record_writer._buffer, io.BytesIO)
            and isinstance(chunk.message_indices, dict)
            and isinstance(chunk.num_messages, int)
            and isinstance(statistics.channel_message_counts, dict)
            and isinstance(chunk_size, int)
        )
    except AttributeError:
        return None
    return _ChunkAccess(chunk, statistics, finalize, chunk_size) if ok else None


def schema_name(model: type[Message]) -> str:
    """The MCAP schema name of a message model (Foxglove's well-known name for images)."""
    return "foxglove.CompressedImage" if model is CompressedImage else f"laif.{model.__name__}"


def schema_data(model: type[Message]) -> bytes:
    """Pydantic's JSON schema of ``model``, as written to the schema record."""
    return json.dumps(model.model_json_schema(), separators=(",", ":")).encode()


class _UnbufferedFile:
    """A write-only file whose every ``write`` goes straight to the OS (survives a SIGKILL of this process).

    The MCAP writer writes whole records (a chunk at a time), so the lack of a
    user-space buffer costs a few system calls per chunk. ``fsync`` after each
    flush makes the data survive a power loss too (off by default).
    """

    def __init__(self, path: Path, fsync: bool) -> None:
        self._file = open(path, "wb", buffering=0)  # noqa: SIM115 (closed by close())
        self._fsync = fsync

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()


class RecordingWriter:
    """Writes a LAIF recording (see the module doc) to a file path or a binary stream (e.g. ``BytesIO``).

    Parameters
    ----------
    output : a path (created, truncated) or a writable binary stream (left open).
    compression : ``zstd`` (default), ``lz4`` or ``none``.
    chunk_size : bytes of messages per chunk before it is compressed and written.
    flush_interval_s : the open chunk is written at least this often by :meth:`maybe_flush`.
    fsync : also ``fsync`` the file at every flush (survives power loss, slower).
    fast_path : append message records to the open chunk directly (the same bytes as mcap's ``add_message``,
        about 5x faster); used only where the installed mcap's writer has the expected internals
        (:attr:`fast_path` says whether it is in use).
    """

    def __init__(
        self,
        output: str | Path | IO[bytes],
        compression: Compression = "zstd",
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = 1.0,
        fsync: bool = False,
        fast_path: bool = True,
    ) -> None:
        if compression not in _COMPRESSION:
            raise RecordingError(f"compression {compression!r}: choose one of {sorted(_COMPRESSION)}")
        self._file: _UnbufferedFile | None = None
        if isinstance(output, str | Path):
            path = Path(output)
            try:
                if path.parent and not path.parent.exists():
                    path.parent.mkdir(parents=True)
                self._file = _UnbufferedFile(path, fsync)
            except OSError as exc:
                raise RecordingError(f"cannot create the recording {path}: {exc}") from None
            stream: Any = self._file
        else:
            stream = output
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._fast = _chunk_access(self._writer) if fast_path else None
        self.fast_path = self._fast is not None
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._unflushed = 0
        self.messages = 0
        self.bytes = 0
        self.closed = False

    # -- channels ----------------------------------------------------------------------------------

    def channel(self, key: str, model: type[Message] | None, kind: str = "publish") -> int:
        """The channel id of ``key`` (registered on first use with the schema of ``model``; None: schemaless)."""
        channel_id = self._channels.get(key)
        if channel_id is not None:
            return channel_id
        schema_id = 0
        if model is not None:
            schema_id = self._schemas.get(model, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(schema_name(model), SCHEMA_ENCODING, schema_data(model))
                self._schemas[model] = schema_id
        metadata = {"laif.kind": kind}
        if model is not None:
            metadata["laif.model"] = model.__name__
        channel_id = self._writer.register_channel(key, MESSAGE_ENCODING, schema_id, metadata)
        self._channels[key] = channel_id
        # Outside the chunks, written at once: a reader can name this channel's messages even if the
        # chunk holding the channel record is lost.
        self._writer.add_metadata(
            CHANNEL_METADATA,
            {
                "id": str(channel_id),
                "topic": key,
                "message_encoding": MESSAGE_ENCODING,
                "schema_name": schema_name(model) if model is not None else "",
                "model": metadata.get("laif.model", ""),
                "kind": kind,
            },
        )
        return channel_id

    def copy_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_name_: str,
        schema_encoding: str,
        schema_bytes: bytes,
        metadata: dict[str, str],
    ) -> int:
        """Register a channel exactly as another file had it (``laif record repair``)."""
        schema_id = 0
        if schema_encoding:
            schema_id = self._writer.register_schema(schema_name_, schema_encoding, schema_bytes)
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id, dict(metadata))
        self._channels[topic] = channel_id
        self._writer.add_metadata(
            CHANNEL_METADATA,
            {
                "id": str(channel_id),
                "topic": topic,
                "message_encoding": message_encoding,
                "schema_name": schema_name_,
                "model": metadata.get("laif.model", ""),
                "kind": metadata.get("laif.kind", "publish"),
            },
        )
        return channel_id

    # -- records -----------------------------------------------------------------------------------

    def write(
        self,
        key: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        model: type[Message] | None = None,
        kind: str = "publish",
    ) -> None:
        """Append one message (``data`` as received) on the channel of ``key``."""
        channel_id = self._channels.get(key) or self.channel(key, model, kind)
        fast = self._fast
        if fast is None:
            self._writer.add_message(
                channel_id,
                log_time=log_time_ns,
                data=data,
                publish_time=publish_time_ns,
                sequence=self.messages & 0xFFFFFFFF,
            )
        else:  # what mcap's Writer.add_message and ChunkBuilder.add_message do, in one pack
            statistics, chunk = fast.statistics, fast.chunk
            if statistics.message_count == 0 or log_time_ns < statistics.message_start_time:
                statistics.message_start_time = log_time_ns
            statistics.message_end_time = max(statistics.message_end_time, log_time_ns)
            statistics.channel_message_counts[channel_id] += 1
            statistics.message_count += 1
            if chunk.num_messages == 0 or log_time_ns < chunk.message_start_time:
                chunk.message_start_time = log_time_ns
            chunk.message_end_time = max(chunk.message_end_time, log_time_ns)
            index = chunk.message_indices.get(channel_id)
            if index is None:
                index = chunk.message_indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
            buffer = chunk.record_writer._buffer
            index.records.append((log_time_ns, buffer.tell()))
            chunk.num_messages += 1
            buffer.write(
                _MESSAGE_HEAD.pack(
                    Opcode.MESSAGE,
                    _MESSAGE_FIXED + len(data),
                    channel_id,
                    self.messages & 0xFFFFFFFF,
                    log_time_ns,
                    publish_time_ns,
                )
            )
            buffer.write(data)
            if buffer.tell() > fast.chunk_size:
                fast.finalize()
        self.messages += 1
        self.bytes += len(data)
        self._unflushed += 1

    def write_message(self, key: str, message: Message, log_time_ns: int | None = None, kind: str = "publish") -> None:
        """Append a message object (encoded as on the wire); log time defaults to now."""
        self.write(
            key,
            message.encode(),
            time.time_ns() if log_time_ns is None else log_time_ns,
            message.stamp_ns,
            type(message),
            kind,
        )

    def add_metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record; values that are not strings are stored as JSON."""
        self._writer.add_metadata(name, {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()})
        self._stream_flush()

    def add_attachment(
        self, name: str, data: bytes, media_type: str = "application/octet-stream", log_time_ns: int | None = None
    ) -> None:
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
        self._stream_flush()

    # -- durability --------------------------------------------------------------------------------

    def flush(self) -> None:
        """Write the open chunk now (it then survives a crash of this process)."""
        if self._unflushed:
            flush = getattr(self._writer, "flush", None)  # mcap > 1.6 may provide it (foxglove/mcap#1839)
            if callable(flush):
                flush()
            else:
                self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]  # mcap <= 1.6
            self._unflushed = 0
        self._stream_flush()
        self._last_flush = time.monotonic()

    def maybe_flush(self) -> None:
        """:meth:`flush` if the last one is ``flush_interval_s`` ago."""
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def _stream_flush(self) -> None:
        flush = getattr(self._stream, "flush", None)
        if callable(flush):
            flush()

    def close(self) -> None:
        """Write the last chunk, the index and the summary; close the file (a stream is left open)."""
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._stream_flush()
        if self._file is not None:
            self._file.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
