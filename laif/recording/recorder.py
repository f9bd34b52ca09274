"""``McapRecorder``: subscribes to the pipeline's keys on Zenoh and writes everything to a recording.

What is recorded
----------------
- Every sample on the subscribed key expressions (default ``laif/<cell>/**``),
  on one channel per concrete key, payload bytes exactly as received,
  log time = receive time here, publish time = the message's ``stamp_ns``.
- Keys in the registry (:data:`laif.common.keys.TOPICS`) are validated with
  their message model; an **invalid payload is counted, logged and not
  written** (the counts per key are in the ``laif.recorder.stats`` metadata
  written at the end). **Keys not in the registry are recorded raw** on
  schemaless ``json`` channels when their payload is JSON (publish time: its
  ``stamp_ns`` if it has one, else the receive time); other payloads on them
  are skipped and counted. An unknown key whose first payload is a valid
  :class:`~laif.common.messages.CompressedImage` (e.g. raw camera frames on
  ``.../perception/<camera>/image``, see :mod:`laif.recording.frames`) gets
  that model and the ``foxglove.CompressedImage`` schema, like the preview.
  ``unknown="skip"`` skips unknown keys altogether.
- The services' status replies (``laif/<cell>/status/*``: version, settings,
  counters) when the recording starts -- as ``laif.service.<name>`` metadata
  records and as messages on the status channels -- and again after each
  repetition ends (the fusion status then lists the repetition's late
  arrivals, which ``laif fuse`` needs for a bit-exact re-run).
- The models already in the store when the recording starts and each newly
  trained one (replies of ``laif/<cell>/model/<skill>/<rep>``), so a
  recording can be re-fused from where the live run started and the result
  compared with what the live run stored.
- ``laif.recording`` metadata: the software version, cell, keys and options.

Bounded memory, every receipt accounted for
-------------------------------------------
Samples are queued by Zenoh's callback and written by one writer thread, so
a slow disk never stalls Zenoh's delivery (nor, through the router, the
robot bridge's publisher); see :mod:`laif.common.recording.writer` for the
file layout and crash tolerance. Where a payload lands, it is bounded:

- per key by its topic's model, as the bus bounds it
  (``Message.MAX_PAYLOAD_BYTES``, read before the bytes are copied out of
  Zenoh); keys not in the registry by ``unknown_max_payload_bytes`` (a raw
  camera frame's bound). An **oversized payload is refused, counted per key
  and logged** (once per key, rate-limited), never copied nor written;
- the queue to the writer by ``max_queue`` samples and ``max_queue_bytes``:
  a sample that does not fit is dropped, counted and logged -- the recorder
  never backs up into Zenoh.

Every sample the callback accepts is counted (``received``) and ends as
exactly one of ``written``, ``invalid``, ``oversized``,
``dropped_queue_full``, ``unknown_skipped`` or ``errors``; :meth:`McapRecorder.stop`
stops accepting under the same lock that queues, then waits until the writer
has written everything queued (as long as it makes progress), so no received
sample is lost at the stop.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Literal

import zenoh
from pydantic import ValidationError

import laif
from laif.common import keys
from laif.common.bus import JSON_ENCODING, RateLimitedLog, bounded_payload
from laif.common.errors import InvalidMessage
from laif.common.messages import (
    CompressedImage,
    Message,
    ModelIndex,
    ModelRecord,
    RepetitionEvent,
    ServiceStatus,
    invalid_message,
)
from laif.common.recording.errors import RecordingError
from laif.common.recording.writer import Compression, RecordingWriter

if TYPE_CHECKING:
    from laif.viz.export import SceneChannels

LOGGER = logging.getLogger("laif.record")


@dataclass
class RecorderStats:
    """Counts of one recording session (also written as ``laif.recorder.stats`` metadata)."""

    received: int = 0  #: samples Zenoh delivered while recording (each ends as one of the counts below)
    written: int = 0
    invalid: int = 0
    oversized: int = 0  #: larger than the key's model allows: refused before the copy, never written
    unknown_recorded: int = 0
    unknown_skipped: int = 0
    dropped_queue_full: int = 0
    replies: int = 0
    errors: int = 0
    scene_errors: int = 0
    after_stop: int = 0  #: delivered after stop() stopped accepting (not in ``received``)
    unwritten_at_stop: int = 0  #: queued but not written when stop() gave up on a writer that made no progress
    invalid_by_key: dict[str, int] = field(default_factory=dict)
    oversized_by_key: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "written": self.written,
            "invalid": self.invalid,
            "oversized": self.oversized,
            "unknown_recorded": self.unknown_recorded,
            "unknown_skipped": self.unknown_skipped,
            "dropped_queue_full": self.dropped_queue_full,
            "replies": self.replies,
            "errors": self.errors,
            "scene_errors": self.scene_errors,
            "after_stop": self.after_stop,
            "unwritten_at_stop": self.unwritten_at_stop,
            "invalid_by_key": dict(self.invalid_by_key),
            "oversized_by_key": dict(self.oversized_by_key),
        }

    def accounted(self) -> int:
        """Received samples whose fate is known: written (not replies), refused, dropped or failed."""
        return (
            self.written + self.invalid + self.oversized + self.unknown_skipped + self.dropped_queue_full + self.errors
        )


class _Reply:
    """A query reply the recorder fetched: its bytes as received and the message they validated as."""

    __slots__ = ("recv_ns", "key", "payload", "message")

    def __init__(self, recv_ns: int, key: str, payload: bytes, message: Message) -> None:
        self.recv_ns, self.key, self.payload, self.message = recv_ns, key, payload, message


class _Metadata:
    __slots__ = ("name", "values")

    def __init__(self, name: str, values: dict[str, Any]) -> None:
        self.name, self.values = name, values


class _Barrier:
    def __init__(self) -> None:
        self.reached = threading.Event()


_STOP = object()
_PUT = zenoh.SampleKind.PUT
_BATCH = 512  # samples the writer takes off the queue at a time


class McapRecorder:
    """Records Zenoh traffic to an MCAP recording; start with :meth:`start` (or ``with``), end with :meth:`stop`.

    Parameters
    ----------
    session : an open Zenoh session (the caller's; not closed here).
    output : recording path or binary stream.
    cell : the work cell (status and model queries, default keys).
    key_exprs : key expressions to subscribe to (default ``laif/<cell>/**``).
    unknown : ``record`` (raw JSON) or ``skip`` samples on keys that are not in the registry.
    query_services : fetch statuses and models (off: only what is published is recorded).
    max_queue : samples waiting for the writer before new ones are dropped (and counted).
    max_queue_bytes : payload bytes waiting for the writer before new samples are dropped (and counted).
    unknown_max_payload_bytes : the payload bound of keys not in the registry (registered keys: their model's).
    foxglove : also write the Foxglove scene channels (:mod:`laif.viz.export`), drawn from the messages as
        they are written, so the file opens in Foxglove as a 3-D scene.
    """

    def __init__(
        self,
        session: zenoh.Session,
        output: str | Path | IO[bytes],
        cell: str = "sim",
        key_exprs: list[str] | None = None,
        compression: Compression = "zstd",
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = 1.0,
        fsync: bool = False,
        unknown: Literal["record", "skip"] = "record",
        query_services: bool = True,
        max_queue: int = 1_000_000,
        query_timeout_s: float = 3.0,
        foxglove: bool = False,
        max_queue_bytes: int = 512 * 1024 * 1024,
        unknown_max_payload_bytes: int = CompressedImage.MAX_PAYLOAD_BYTES,
    ) -> None:
        self.session = session
        self.output = output
        self.cell = cell
        self.key_exprs = list(key_exprs) if key_exprs else [f"laif/{cell}/**"]
        self.compression = compression
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        self.unknown = unknown
        self.query_services = query_services
        self.max_queue = max_queue
        self.max_queue_bytes = max_queue_bytes
        self.unknown_max_payload_bytes = unknown_max_payload_bytes
        self.query_timeout_s = query_timeout_s
        self.foxglove = foxglove
        self._scene: SceneChannels | None = None
        self.stats = RecorderStats()
        self._samples: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._tasks: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._subscribers: list[zenoh.Subscriber] = []
        self._writer: RecordingWriter | None = None
        self._writer_thread: threading.Thread | None = None
        self._query_thread: threading.Thread | None = None
        self._routes: dict[str, tuple[type[Message] | None, bool, Any]] = {}  # key -> (model, drawn, validator)
        self._limits: dict[str, tuple[int, bool]] = {}  # key -> (payload bound, registered): Zenoh's threads
        self._lock = threading.Lock()  # the callback's accept-count-queue against stop() and the writer's release
        self._accepting = False
        self._queued = 0
        self._queued_bytes = 0
        self._written_progress = 0  # items the writer took off the queue (stop's progress watch)
        self._warn = RateLimitedLog(LOGGER)
        self._error: BaseException | None = None
        self.started = False
        self.stopped = False

    # -- lifecycle ---------------------------------------------------------------------------------

    def start(self) -> McapRecorder:
        self._writer = RecordingWriter(
            self.output, self.compression, self.chunk_size, self.flush_interval_s, self.fsync
        )
        if self.foxglove:
            from laif.viz.export import SceneChannels  # foxglove-sdk only when asked for

            self._scene = SceneChannels(self._writer)
        self._writer.add_metadata(
            "laif.recording",
            {
                "software": "laif",
                "version": laif.__version__,
                "cell": self.cell,
                "keys": self.key_exprs,
                "started_ns": str(time.time_ns()),
                "host": socket.gethostname(),
                "pid": str(os.getpid()),
                "compression": self.compression,
                "chunk_size": str(self.chunk_size),
                "flush_interval_s": str(self.flush_interval_s),
                "unknown_keys": self.unknown,
                "invalid_payloads": "counted, not written",
                "clock": "log_time = receive time at the recorder, publish_time = the message's stamp_ns (capture)",
            },
        )
        self._writer_thread = threading.Thread(target=self._write_loop, name="laif-record-writer", daemon=True)
        self._writer_thread.start()
        self._accepting = True
        for expr in self.key_exprs:
            self._subscribers.append(self.session.declare_subscriber(expr, self._on_sample))
        if self.query_services:
            if "*" not in self.cell:  # a wildcard cell: statuses and models only after each cell's repetitions
                self._tasks.put(("statuses", self.cell))
                self._tasks.put(("models", self.cell))
            self._query_thread = threading.Thread(target=self._query_loop, name="laif-record-query", daemon=True)
            self._query_thread.start()
        self.started = True
        LOGGER.info("recording %s to %s", ", ".join(self.key_exprs), self.output)
        return self

    def stop(self, timeout_s: float = 10.0) -> RecorderStats:
        """Stop subscribing, write every sample received, let pending queries finish, write the summary, close.

        The writer gets as long as it needs for what was queued while it makes progress; ``timeout_s`` is how
        long it may go without writing anything before the rest is given up (counted as ``unwritten_at_stop``).
        """
        if self.stopped or not self.started:
            return self.stats
        self.stopped = True
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except zenoh.ZError as exc:
                LOGGER.debug("undeclare failed: %s", exc)
        self._subscribers.clear()
        with self._lock:  # a callback still running past the undeclare counts as after_stop, never half-queued
            self._accepting = False
            barrier = _Barrier()
            self._samples.put(barrier)  # every sample received so far is written, its queries are queued
        self._wait_for_writer(barrier, timeout_s)
        deadline = time.monotonic() + timeout_s
        if self._query_thread is not None:
            self._tasks.put(_STOP)
            self._query_thread.join(max(0.1, deadline - time.monotonic()))
        self._samples.put(_STOP)
        assert self._writer_thread is not None
        self._writer_thread.join(max(1.0, deadline - time.monotonic()))
        if self._writer_thread.is_alive():
            LOGGER.error("the recording writer did not finish within %.0f s", timeout_s)
        if self._error is not None:
            raise RecordingError(f"writing {self.output} failed: {self._error}") from self._error
        LOGGER.info(
            "recorded %d of %d messages received (%d invalid, %d oversized, %d dropped) to %s",
            self.stats.written,
            self.stats.received,
            self.stats.invalid,
            self.stats.oversized,
            self.stats.dropped_queue_full,
            self.output,
        )
        return self.stats

    def _wait_for_writer(self, barrier: _Barrier, stall_s: float) -> None:
        """Until the writer reaches ``barrier``, or makes no progress for ``stall_s`` (then counted and logged)."""
        progress, since = self._written_progress, time.monotonic()
        while not barrier.reached.wait(0.05):
            if self._written_progress != progress:
                progress, since = self._written_progress, time.monotonic()
            elif time.monotonic() - since >= stall_s or self._error is not None:
                with self._lock:
                    self.stats.unwritten_at_stop = self._queued
                LOGGER.error(
                    "the recording writer wrote nothing for %.0f s: %d received samples are not in %s",
                    stall_s,
                    self.stats.unwritten_at_stop,
                    self.output,
                )
                return

    @property
    def failed(self) -> bool:
        """The writer thread stopped on an error (disk full...); :meth:`stop` raises it."""
        return self._error is not None

    def __enter__(self) -> McapRecorder:
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # -- Zenoh thread ------------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != _PUT:
            return
        recv_ns = time.time_ns()
        key = str(sample.key_expr)
        bound = self._limits.get(key)
        if bound is None:
            bound = self._limits[key] = self._payload_limit(key)
        limit, registered = bound
        payload = sample.payload
        size = len(payload)  # read before the bytes are copied out of Zenoh
        # Copied outside the lock (a frame is megabytes), never when it is too large to be recorded.
        data = payload.to_bytes() if size <= limit else None
        stats = self.stats
        with self._lock:
            if not self._accepting:
                stats.after_stop += 1
                return
            stats.received += 1
            if data is None:
                stats.oversized += 1
                stats.oversized_by_key[key] = stats.oversized_by_key.get(key, 0) + 1
                topic = f"oversized:{key}"
                problem = f"payload of {size} bytes exceeds the {limit} bytes its model allows"
            elif self._queued >= self.max_queue or self._queued_bytes + size > self.max_queue_bytes:
                stats.dropped_queue_full += 1
                topic = "queue-full"
                problem = (
                    f"the writer is behind ({self._queued} samples, {self._queued_bytes} bytes queued; "
                    f"bounds {self.max_queue}, {self.max_queue_bytes})"
                )
            else:
                self._queued += 1
                self._queued_bytes += size
                # The encoding only matters on keys not in the registry (is it JSON?).
                self._samples.put((recv_ns, key, data, None if registered else str(sample.encoding)))
                return
        self._warn.warning(topic, f"not recording a message on {key}: {problem}")  # once per key / the queue

    def _payload_limit(self, key: str) -> tuple[int, bool]:
        """The largest payload recorded on ``key`` (its topic's model's bound, as the bus applies it), and whether
        the key is in the registry."""
        topic = keys.topic_for_key(key)
        if topic is not None and topic.model is not None:
            return topic.model.MAX_PAYLOAD_BYTES, True
        return self.unknown_max_payload_bytes, False

    # -- writer thread -----------------------------------------------------------------------------

    def _write_loop(self) -> None:
        writer = self._writer
        assert writer is not None
        get, get_nowait, empty = self._samples.get, self._samples.get_nowait, queue.Empty
        timeout = max(0.01, self.flush_interval_s / 4)
        write_sample = self._write_sample
        try:
            running = True
            while running:
                try:
                    batch = [get(timeout=timeout)]
                except empty:
                    writer.maybe_flush()
                    continue
                try:  # what else is queued, in one go: the queue's accounting once per batch
                    for _ in range(_BATCH - 1):
                        batch.append(get_nowait())
                except empty:
                    pass
                done = done_bytes = 0
                for item in batch:
                    if type(item) is tuple:
                        try:
                            write_sample(writer, *item)
                        except (OSError, ValueError, RecordingError):
                            raise
                        except Exception:  # one odd sample must not end the recording
                            self.stats.errors += 1
                            LOGGER.exception("cannot record a sample on %s", item[1])
                        done += 1
                        done_bytes += len(item[2])
                        continue
                    if done:  # a barrier or stop after these samples sees them accounted for
                        self._release(done, done_bytes)
                        done = done_bytes = 0
                    if item is _STOP:
                        running = False
                        break
                    if isinstance(item, _Reply):
                        writer.write(
                            item.key,
                            item.payload,
                            item.recv_ns,
                            item.message.stamp_ns,
                            type(item.message),
                            kind="reply",
                        )
                        self.stats.replies += 1
                        if self._scene is not None and isinstance(item.message, ModelRecord):
                            self._draw(item.key, item.message, item.recv_ns)
                    elif isinstance(item, _Metadata):
                        writer.add_metadata(item.name, item.values)
                    elif isinstance(item, _Barrier):
                        item.reached.set()
                if done:
                    self._release(done, done_bytes)
                writer.maybe_flush()
        except BaseException as exc:  # reported by stop()
            self._error = exc
            LOGGER.exception("the recording writer failed")
        finally:
            try:
                writer.add_metadata("laif.recorder.stats", {**self.stats.as_dict(), "stopped_ns": str(time.time_ns())})
                writer.close()
            except Exception:
                LOGGER.exception("closing the recording failed")

    def _release(self, samples: int, payload_bytes: int) -> None:
        """Room in the queue's bounds for ``samples`` the writer is done with."""
        with self._lock:
            self._queued -= samples
            self._queued_bytes -= payload_bytes
        self._written_progress += samples

    def _write_sample(
        self, writer: RecordingWriter, recv_ns: int, key: str, payload: bytes, encoding: str | None
    ) -> None:
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = self._route(key, payload)
        model, draw, validate = route
        stats = self.stats
        if model is not None:
            try:
                try:
                    message = validate(payload)  # Message.decode without its two Python frames (every message)
                except ValidationError as exc:
                    raise invalid_message(model.__name__, exc) from None
            except InvalidMessage as exc:
                stats.invalid += 1
                stats.invalid_by_key[key] = stats.invalid_by_key.get(key, 0) + 1
                self._warn.warning(f"invalid:{key}", f"not recording an invalid message on {key}: {exc}")
                return
            writer.write(key, payload, recv_ns, message.stamp_ns, model)
            stats.written += 1
            if draw:
                self._draw(key, message, recv_ns)
            if model is RepetitionEvent:
                self._on_event(message, keys.cell_of(key))  # type: ignore[arg-type]
            return
        if self.unknown == "skip" or not _is_json(payload, encoding):
            stats.unknown_skipped += 1
            return
        writer.write(key, payload, recv_ns, _stamp(payload, recv_ns), None)
        stats.written += 1
        stats.unknown_recorded += 1

    def _route(self, key: str, payload: bytes) -> tuple[type[Message] | None, bool, Any]:
        """The model of ``key``'s messages (from its first payload for an unknown key), whether it is drawn, and
        its JSON validator."""
        topic = keys.topic_for_key(key)
        model = topic.model if topic is not None else None
        if model is None and self.unknown == "record" and _is_compressed_image(payload):
            model = CompressedImage  # e.g. raw frames on .../perception/<camera>/image: Foxglove shows them
        drawn = self._scene is not None and model is not None and self._scene.scene.draws(model)
        return model, drawn, None if model is None else model.__pydantic_validator__.validate_json

    def _draw(self, key: str, message: Message, recv_ns: int) -> None:
        """The scene of one recorded message; a failure costs only the drawing (counted), never the recording."""
        assert self._scene is not None
        try:
            self._scene.add(key, message, recv_ns)
        except Exception:  # noqa: BLE001
            self.stats.scene_errors += 1
            self._warn.warning(f"scene:{key}", f"cannot draw a message of {key} (it is recorded)")

    def _on_event(self, event: RepetitionEvent, cell: str) -> None:
        """After a repetition: the statuses (fusion's late arrivals) and the trained model."""
        if not self.query_services:
            return
        if event.event in ("stopped", "aborted", "trained"):
            self._tasks.put(("statuses", cell))
        if event.event == "trained":
            self._tasks.put(("model", cell, event.skill, event.repetition))

    # -- query thread ------------------------------------------------------------------------------

    def _query_loop(self) -> None:
        first_statuses = True
        while True:
            task = self._tasks.get()
            if task is _STOP:
                return
            try:
                if task[0] == "statuses":
                    self._fetch_statuses(task[1], as_metadata=first_statuses)
                    first_statuses = False
                elif task[0] == "models":
                    self._fetch_models(task[1])
                elif task[0] == "model":
                    self._fetch(keys.MODEL.key(task[1], skill=task[2], repetition=task[3]), ModelRecord)
            except Exception as exc:  # noqa: BLE001 - a failed query must not stop the recording
                LOGGER.warning("query %s failed: %s", task, exc)

    def _fetch(self, selector: str, model: type[Message]) -> list[Message]:
        """Every valid reply to ``selector`` (from all matching queryables), each queued for writing."""
        replies = []
        # No consolidation: the services all answer a status query on the queried wildcard key, and
        # Zenoh's default consolidation would keep one of those replies only.
        for reply in self.session.get(
            selector,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=self.query_timeout_s,
        ):
            if reply.ok is None:
                LOGGER.debug("error reply to %s: %s", selector, reply.err.payload.to_string())
                continue
            try:
                payload = bounded_payload(reply.ok.payload, model)  # as Bus.query bounds a reply
                message = model.decode(payload)
            except InvalidMessage as exc:
                LOGGER.warning("invalid reply to %s: %s", selector, exc)
                continue
            replies.append(message)
            key = str(reply.ok.key_expr)
            if isinstance(message, ServiceStatus):  # the services answer on the queried (wildcard) key
                key = selector.rpartition("/")[0] + "/" + message.service
            self._samples.put(_Reply(time.time_ns(), key, payload, message))
        return replies

    def _fetch_statuses(self, cell: str, as_metadata: bool) -> None:
        for status in self._fetch(keys.STATUS.pattern(cell), ServiceStatus):
            assert isinstance(status, ServiceStatus)
            if as_metadata:
                self._samples.put(
                    _Metadata(
                        f"laif.service.{status.service}",
                        {
                            "service": status.service,
                            "version": status.version,
                            "state": status.state,
                            "stamp_ns": str(status.stamp_ns),
                            "settings": status.settings,
                            "counters": status.counters,
                        },
                    )
                )

    def _fetch_models(self, cell: str) -> None:
        for index in self._fetch(keys.MODEL_INDEX.key(cell), ModelIndex):
            assert isinstance(index, ModelIndex)
            for entry in index.entries:
                self._fetch(keys.MODEL.key(cell, skill=entry.skill, repetition=entry.repetition), ModelRecord)


def _is_compressed_image(payload: bytes) -> bool:
    try:
        CompressedImage.decode(payload)
    except InvalidMessage:
        return False
    return True


def _is_json(payload: bytes, encoding: str | None) -> bool:
    if encoding is not None and encoding.startswith(JSON_ENCODING):
        return True
    head = payload[:1]
    if head not in (b"{", b"["):
        return False
    try:
        json.loads(payload)
    except ValueError:
        return False
    return True


def _stamp(payload: bytes, default: int) -> int:
    """``stamp_ns`` of a JSON payload (without full validation), else ``default``."""
    try:
        stamp = json.loads(payload).get("stamp_ns")
    except (ValueError, AttributeError):
        return default
    return stamp if isinstance(stamp, int) and 0 <= stamp < 1 << 63 else default
