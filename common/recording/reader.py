"""Reading LAIF recordings (and any MCAP file), recovering what can be recovered from damaged ones.

:class:`McapFile` reads the file linearly, record by record, with its own
framing, so that damage is contained:

- a file that does not start with the MCAP magic is refused at once
  (:class:`~laif.common.recording.errors.NotMcapError`);
- a file without footer (the recorder was killed, or is still writing) is
  read up to its last complete record: every complete chunk is recovered,
  the partial last one is reported;
- a chunk whose data is corrupt (CRC mismatch, undecompressable) is skipped
  and reported, the chunks after it are read;
- bytes whose record framing is broken are skipped up to the next record
  that parses as a valid chunk (CRC checked).

Channel definitions come from the summary (complete files), the channel
records, and the ``laif.channel`` metadata records that
:class:`~laif.common.recording.writer.RecordingWriter` writes outside the chunks, so
a lost chunk loses only its own messages. Every problem is a sentence in
:attr:`McapFile.problems` naming the byte offset; with ``strict=True`` the
first one raises :class:`~laif.common.recording.errors.DamagedRecordingError`.
"""

from __future__ import annotations

import io
import mmap
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema, Statistics

from laif.common.errors import InvalidMessage
from laif.common.messages import ALL_MESSAGES
from laif.common.messages import Message as LaifMessage
from laif.common.recording.errors import DamagedRecordingError, NotMcapError, RecordingError
from laif.common.recording.writer import CHANNEL_METADATA

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_FRAME = struct.Struct("<BQ")
_FOOTER_RECORD = 1 + 8 + 8 + 8 + 4
_KNOWN = {int(op) for op in Opcode}
_MODELS: dict[str, type[LaifMessage]] = {m.__name__: m for m in ALL_MESSAGES}
_MAX_CHUNK = 1 << 31


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of the file: its topic (the Zenoh key), encodings, schema and metadata."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str = ""
    schema_encoding: str = ""
    schema_data: bytes = b""
    metadata: dict[str, str] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """``publish`` (a published stream) or ``reply`` (a query reply the recorder fetched)."""
        return self.metadata.get("laif.kind", "publish")

    @property
    def model(self) -> type[LaifMessage] | None:
        """The LAIF message model of this channel's messages, if it has one (LAIF messages are JSON)."""
        if self.message_encoding != "json":
            return None
        name = self.metadata.get("laif.model") or self.schema_name.rpartition(".")[2]
        return _MODELS.get(name)


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording: data as received, receive time (log) and capture stamp (publish)."""

    channel: ChannelInfo
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    @property
    def topic(self) -> str:
        return self.channel.topic

    def decode(self) -> LaifMessage:
        """The validated message (raises :class:`RecordingError` for a channel without a LAIF model)."""
        model = self.channel.model
        if model is None:
            raise RecordingError(
                f"channel {self.topic} has no LAIF message model (schema {self.channel.schema_name!r})"
            )
        return model.decode(self.data)


def matches(patterns: Iterable[str] | None, topic: str) -> bool:
    """Whether ``topic`` is matched by any pattern in ``patterns`` (None matches all).

    A pattern is a Zenoh key expression (``laif/sim/**``), or, starting with
    ``/``, a topic name matched exactly: the Foxglove scene's ``/tf``, ``/paths``
    (no key expression starts with ``/``).
    """
    if patterns is None:
        return True
    exact = [p for p in patterns if p.startswith("/")]
    if topic in exact:
        return True
    try:
        key = zenoh.KeyExpr(topic)
    except zenoh.ZError:
        return any(p == topic for p in patterns)
    return any(_key_expr(p).includes(key) for p in patterns if not p.startswith("/"))


_KEY_EXPRS: dict[str, zenoh.KeyExpr] = {}


def _key_expr(pattern: str) -> zenoh.KeyExpr:
    expr = _KEY_EXPRS.get(pattern)
    if expr is None:
        try:
            expr = _KEY_EXPRS[pattern] = zenoh.KeyExpr(pattern)
        except zenoh.ZError as exc:
            raise RecordingError(f"key expression {pattern!r} is not valid: {exc}") from None
    return expr


class McapFile:
    """A recording opened for reading; each iteration reads the file again from the start.

    Parameters
    ----------
    source : a path, the bytes of a file, or a binary stream (read whole).
    strict : raise :class:`DamagedRecordingError` at the first problem instead of recovering.
    """

    def __init__(self, source: str | Path | bytes | bytearray | memoryview | IO[bytes], strict: bool = False) -> None:
        self.name = str(source) if isinstance(source, str | Path) else "<stream>"
        self.strict = strict
        self._mmap: mmap.mmap | None = None
        if isinstance(source, str | Path):
            path = Path(source)
            try:
                with open(path, "rb") as handle:
                    size = path.stat().st_size
                    if size == 0:
                        raise NotMcapError(f"{path} is empty, not an MCAP file")
                    self._mmap = mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ)
            except FileNotFoundError:
                raise RecordingError(f"no such recording: {path}") from None
            except IsADirectoryError:
                raise RecordingError(f"{path} is a directory, not a recording") from None
            except OSError as exc:
                raise RecordingError(f"cannot read {path}: {exc}") from None
            self._data: Any = self._mmap
        elif isinstance(source, bytes | bytearray | memoryview):
            self._data = bytes(source)
        else:
            self._data = source.read()
        if len(self._data) < len(MAGIC) or self._data[: len(MAGIC)] != MAGIC:
            start = bytes(self._data[:8])
            raise NotMcapError(
                f"{self.name} is not an MCAP file (it starts with {start!r}, not the MCAP magic)"
                if start
                else f"{self.name} is empty, not an MCAP file"
            )
        self._problems: list[str] = []
        self.header: Header | None = None
        self._channels: dict[int, ChannelInfo] = {}
        self._metadata: list[tuple[str, dict[str, str]]] = []
        self._attachments: list[Attachment] = []
        self.statistics: Statistics | None = None
        self._complete = False
        self._scanned = False
        self._summary_channels: dict[int, ChannelInfo] = {}
        self._read_summary()

    # What a complete read found (the file is read once on first access).

    @property
    def problems(self) -> list[str]:
        """Every damage found, as sentences naming byte offsets (empty for an intact file)."""
        if not self._scanned:
            self.scan()
        return self._problems

    @property
    def complete(self) -> bool:
        """Closed cleanly (footer) and nothing damaged."""
        if not self._scanned:
            self.scan()
        return self._complete

    @property
    def channels(self) -> dict[int, ChannelInfo]:
        if not self._scanned:
            self.scan()
        return self._channels

    @property
    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """``(name, values)`` of every metadata record but the ``laif.channel`` ones, in file order."""
        if not self._scanned:
            self.scan()
        return self._metadata

    @property
    def attachments(self) -> list[Attachment]:
        if not self._scanned:
            self.scan()
        return self._attachments

    def close(self) -> None:
        if self._mmap is not None:
            self._mmap.close()
            self._mmap = None

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- public iteration --------------------------------------------------------------------------

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        kinds: Iterable[str] | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in file order (the recorder's receive order), filtered.

        ``topics`` are Zenoh key expressions matched against channel topics, or
        topic names starting with ``/`` matched exactly (:func:`matches`);
        ``start_ns``/``end_ns`` bound the log time (``[start, end)``);
        ``kinds`` selects ``publish`` and/or ``reply`` channels.
        """
        patterns = None if topics is None else list(topics)
        kind_set = None if kinds is None else set(kinds)
        selected: dict[int, bool] = {}
        for record in self._records():
            if not isinstance(record, RecordedMessage):
                continue
            channel = record.channel
            keep = selected.get(channel.id)
            if keep is None:
                keep = selected[channel.id] = matches(patterns, channel.topic) and (
                    kind_set is None or channel.kind in kind_set
                )
            if not keep:
                continue
            if start_ns is not None and record.log_time_ns < start_ns:
                continue
            if end_ns is not None and record.log_time_ns >= end_ns:
                continue
            yield record

    def decoded(
        self, topics: Iterable[str] | None = None, **filters: Any
    ) -> Iterator[tuple[RecordedMessage, LaifMessage]]:
        """``(recorded, message)`` for every message with a LAIF model that validates (others are skipped)."""
        for recorded in self.messages(topics, **filters):
            model = recorded.channel.model
            if model is None:
                continue
            try:
                yield recorded, model.decode(recorded.data)
            except InvalidMessage as exc:
                self._problem(
                    f"message on {recorded.topic} at log time {recorded.log_time_ns} does not validate: {exc}"
                )

    def scan(self) -> McapFile:
        """Read the whole file (fills channels, metadata, attachments, problems); returns self."""
        for _ in self._records():
            pass
        return self

    def metadata_dict(self, name: str) -> dict[str, str] | None:
        """The first metadata record called ``name`` (after :meth:`scan` or an iteration), or None."""
        return next((values for n, values in self.metadata if n == name), None)

    # -- the linear reader -------------------------------------------------------------------------

    def _problem(self, text: str) -> None:
        if self.strict:
            raise DamagedRecordingError(self.name, [*self._problems, text])
        if text not in self._problems:
            self._problems.append(text)

    def _read_summary(self) -> None:
        """Channels of the summary section, if the file has a valid footer (lets orphaned messages be named)."""
        data, size = self._data, len(self._data)
        if size < len(MAGIC) * 2 + _FOOTER_RECORD or data[size - len(MAGIC) :] != MAGIC:
            return
        start = size - len(MAGIC) - _FOOTER_RECORD
        try:
            opcode, length = _FRAME.unpack_from(data, start)
            if opcode != Opcode.FOOTER or length != _FOOTER_RECORD - 9:
                return
            footer = Footer.read(ReadDataStream(io.BytesIO(bytes(data[start + 9 : start + _FOOTER_RECORD]))))
            if footer.summary_start == 0 or footer.summary_start >= start:
                return
            schemas: dict[int, Schema] = {}
            pos = footer.summary_start
            while pos < start:
                opcode, length = _FRAME.unpack_from(data, pos)
                body = bytes(data[pos + 9 : pos + 9 + length])
                if opcode == Opcode.SCHEMA:
                    schema = Schema.read(ReadDataStream(io.BytesIO(body)))
                    schemas[schema.id] = schema
                elif opcode == Opcode.CHANNEL:
                    channel = Channel.read(ReadDataStream(io.BytesIO(body)))
                    self._summary_channels[channel.id] = _channel_info(channel, schemas.get(channel.schema_id))
                pos += 9 + length
        except Exception:  # noqa: BLE001 - a damaged summary only means reading without it
            self._summary_channels = {}

    def _records(self) -> Iterator[Any]:
        """Every record in file order, chunks broken up into their messages, with recovery (see the module doc)."""
        data, size = self._data, len(self._data)
        self._problems, self._metadata, self._attachments, self._channels = [], [], [], {}
        self._complete = self._scanned = False
        schemas: dict[int, Schema] = {}
        from_metadata: dict[int, ChannelInfo] = {}
        orphans: dict[int, int] = {}
        footer_seen = False
        in_summary = False
        pos = len(MAGIC)
        first = True
        while pos < size:
            if size - pos < 9:
                self._problem(f"truncated: {size - pos} stray bytes at the end (byte {pos} of {size})")
                break
            opcode, length = _FRAME.unpack_from(data, pos)
            end = pos + 9 + length
            if opcode not in _KNOWN or (first and opcode != Opcode.HEADER):
                resync = self._resync(pos + 1)
                self._problem(
                    f"unreadable bytes {pos}..{resync} (no valid record starts at byte {pos}): "
                    + ("skipped to the next valid chunk" if resync < size else "nothing after it is readable")
                )
                pos = resync
                continue
            if end > size:
                name = Opcode(opcode).name.title().replace("_", "")
                self._problem(
                    f"truncated at byte {size}: the {name} record at byte {pos} needs {length} bytes, "
                    f"{size - pos - 9} are there; every record before it was read "
                    "(the recording was not closed: crash, or still being written)"
                )
                break
            first = False
            body = data[pos + 9 : end]
            try:
                if opcode == Opcode.CHUNK:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(bytes(body))))
                    try:
                        inner = _chunk_records(chunk)
                    except ValueError as exc:
                        self._problem(
                            f"chunk at byte {pos} (log time {chunk.message_start_time}.."
                            f"{chunk.message_end_time}) is corrupt ({exc}): its messages are lost, "
                            "the chunks after it are read"
                        )
                        pos = end
                        continue
                    for record in inner:
                        yield from self._handle(record, schemas, from_metadata, orphans, in_summary)
                elif opcode in (
                    Opcode.SCHEMA,
                    Opcode.CHANNEL,
                    Opcode.MESSAGE,
                    Opcode.METADATA,
                    Opcode.ATTACHMENT,
                    Opcode.STATISTICS,
                    Opcode.HEADER,
                    Opcode.FOOTER,
                ):
                    record = _read_record(opcode, bytes(body), length)
                    if isinstance(record, Header):
                        self.header = record
                    elif isinstance(record, Footer):
                        footer_seen = True
                        if size - end < len(MAGIC):
                            self._problem(
                                f"truncated at byte {size}: the MCAP magic after the footer is cut "
                                "(every record was read)"
                            )
                        elif data[end : end + len(MAGIC)] != MAGIC:
                            self._problem(f"the footer at byte {pos} is not followed by the MCAP magic")
                        pos = end + len(MAGIC)
                        break
                    else:
                        yield from self._handle(record, schemas, from_metadata, orphans, in_summary)
                elif opcode == Opcode.DATA_END:
                    in_summary = True
            except DamagedRecordingError:
                raise
            except Exception as exc:  # noqa: BLE001 - any parse failure is damage, reported with its offset
                resync = self._resync(end if end <= size else pos + 1)
                self._problem(
                    f"the {Opcode(opcode).name.lower()} record at byte {pos} does not parse "
                    f"({type(exc).__name__}: {exc}); skipped to byte {resync}"
                )
                pos = resync
                continue
            pos = end
        if orphans:
            lost = ", ".join(f"id {cid}: {n}" for cid, n in sorted(orphans.items()))
            self._problem(f"messages of channels never defined in the readable part were skipped ({lost})")
        if not footer_seen:
            self._problem(
                "no footer: the recording was not closed cleanly (recorder killed?); "
                "everything up to the last complete chunk was read"
            )
        elif pos < size:
            self._problem(f"{size - pos} bytes after the footer were ignored")
        self._complete = footer_seen and not self._problems
        self._scanned = True

    def _handle(
        self,
        record: Any,
        schemas: dict[int, Schema],
        from_metadata: dict[int, ChannelInfo],
        orphans: dict[int, int],
        in_summary: bool,
    ) -> Iterator[Any]:
        if isinstance(record, Message):
            channel = (
                self._channels.get(record.channel_id)
                or from_metadata.get(record.channel_id)
                or self._summary_channels.get(record.channel_id)
            )
            if channel is None:
                orphans[record.channel_id] = orphans.get(record.channel_id, 0) + 1
                return
            self._channels.setdefault(channel.id, channel)
            yield RecordedMessage(channel, record.log_time, record.publish_time, record.sequence, record.data)
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.id not in self._channels:
                self._channels[record.id] = _channel_info(record, schemas.get(record.schema_id))
        elif isinstance(record, Metadata):
            if record.name == CHANNEL_METADATA:
                info = _channel_from_metadata(record.metadata)
                if info is not None:
                    from_metadata.setdefault(info.id, info)
            elif not in_summary:
                self._metadata.append((record.name, dict(record.metadata)))
        elif isinstance(record, Attachment):
            self._attachments.append(record)
        elif isinstance(record, Statistics):
            self.statistics = record
        yield from ()

    def _resync(self, start: int) -> int:
        """The offset of the next record at or after ``start`` that parses as a valid chunk (else the end)."""
        data, size = self._data, len(self._data)
        pos = start
        while True:
            pos = data.find(b"\x06", pos)
            if pos < 0 or pos + 9 > size:
                return size
            _, length = _FRAME.unpack_from(data, pos)
            if 0 < length < _MAX_CHUNK and pos + 9 + length <= size:
                try:
                    chunk = Chunk.read(ReadDataStream(io.BytesIO(bytes(data[pos + 9 : pos + 9 + length]))))
                    if chunk.compression in ("", "zstd", "lz4") and chunk.uncompressed_crc != 0:
                        _chunk_records(chunk)
                        return pos
                except Exception:  # noqa: BLE001 - not a chunk here: keep looking
                    pass
            pos += 1

    # -- summaries ---------------------------------------------------------------------------------

    def info(self) -> dict[str, Any]:
        """What ``laif record info`` prints: channels, counts, times, metadata, problems (reads the file)."""
        per: dict[int, dict[str, Any]] = {}
        first_log = last_log = None
        total = 0
        for message in self.messages():
            entry = per.get(message.channel.id)
            if entry is None:
                entry = per[message.channel.id] = {
                    "count": 0,
                    "bytes": 0,
                    "first_ns": message.log_time_ns,
                    "last_ns": message.log_time_ns,
                }
            entry["count"] += 1
            entry["bytes"] += len(message.data)
            entry["first_ns"] = min(entry["first_ns"], message.log_time_ns)
            entry["last_ns"] = max(entry["last_ns"], message.log_time_ns)
            first_log = message.log_time_ns if first_log is None else min(first_log, message.log_time_ns)
            last_log = message.log_time_ns if last_log is None else max(last_log, message.log_time_ns)
            total += 1
        channels = []
        for channel_id, entry in sorted(per.items(), key=lambda item: self.channels[item[0]].topic):
            channel = self.channels[channel_id]
            span = (entry["last_ns"] - entry["first_ns"]) / 1e9
            channels.append(
                {
                    "topic": channel.topic,
                    "schema": channel.schema_name or None,
                    "encoding": channel.message_encoding,
                    "kind": channel.kind,
                    "messages": entry["count"],
                    "bytes": entry["bytes"],
                    "first_log_time_ns": entry["first_ns"],
                    "last_log_time_ns": entry["last_ns"],
                    "duration_s": span,
                    "rate_hz": (entry["count"] - 1) / span if span > 0 else None,
                }
            )
        if self.statistics is not None and self._complete and self.statistics.message_count != total:
            self._problems.append(f"the summary counts {self.statistics.message_count} messages, {total} were read")
            self._complete = False
        recording = self.metadata_dict("laif.recording") or {}
        services = sorted(
            name.removeprefix("laif.service.") for name, _ in self.metadata if name.startswith("laif.service.")
        )
        return {
            "file": self.name,
            "bytes": len(self._data),
            "complete": self.complete,
            "library": self.header.library if self.header is not None else None,
            "messages": total,
            "start_ns": first_log,
            "end_ns": last_log,
            "duration_s": (last_log - first_log) / 1e9 if total else 0.0,
            "channels": channels,
            "recording": recording,
            "services": services,
            "metadata": sorted({name for name, _ in self.metadata}),
            "attachments": [a.name for a in self.attachments],
            "problems": list(self.problems),
        }


def _read_record(opcode: int, body: bytes, length: int) -> Any:
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, length)
    reader = {
        Opcode.SCHEMA: Schema,
        Opcode.CHANNEL: Channel,
        Opcode.METADATA: Metadata,
        Opcode.ATTACHMENT: Attachment,
        Opcode.STATISTICS: Statistics,
        Opcode.HEADER: Header,
        Opcode.FOOTER: Footer,
    }[Opcode(opcode)]
    return reader.read(stream)


def _chunk_records(chunk: Chunk) -> list[Any]:
    """The records inside a chunk; ValueError if it does not decompress, fails its CRC or does not parse."""
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise ValueError(f"unknown compression {chunk.compression!r}")
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - zstd/lz4 raise their own error types
        raise ValueError(f"{chunk.compression} data does not decompress: {exc}") from None
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"decompressed to {len(data)} bytes, the chunk says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("CRC mismatch")
    records: list[Any] = []
    pos, size = 0, len(data)
    while pos < size:
        if size - pos < 9:
            raise ValueError(f"{size - pos} stray bytes at the end of the chunk")
        opcode, length = _FRAME.unpack_from(data, pos)
        if pos + 9 + length > size:
            raise ValueError(f"a record at chunk byte {pos} runs past the chunk's end")
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            try:
                records.append(_read_record(opcode, bytes(data[pos + 9 : pos + 9 + length]), length))
            except Exception as exc:  # noqa: BLE001
                raise ValueError(f"record at chunk byte {pos} does not parse: {exc}") from None
        pos += 9 + length
    return records


def _channel_info(channel: Channel, schema: Schema | None) -> ChannelInfo:
    return ChannelInfo(
        channel.id,
        channel.topic,
        channel.message_encoding,
        schema.name if schema is not None else "",
        schema.encoding if schema is not None else "",
        bytes(schema.data) if schema is not None else b"",
        dict(channel.metadata),
    )


def _channel_from_metadata(values: dict[str, str]) -> ChannelInfo | None:
    try:
        channel_id = int(values["id"])
    except (KeyError, ValueError):
        return None
    model = _MODELS.get(values.get("model", ""))
    schema_data = b""
    if model is not None:
        from laif.common.recording.writer import schema_data as model_schema

        schema_data = model_schema(model)
    metadata = {"laif.kind": values.get("kind", "publish")}
    if model is not None:
        metadata["laif.model"] = model.__name__
    return ChannelInfo(
        channel_id,
        values.get("topic", f"<channel {channel_id}>"),
        values.get("message_encoding", "json"),
        values.get("schema_name", ""),
        "jsonschema" if model is not None else "",
        schema_data,
        metadata,
    )
