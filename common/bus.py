"""Zenoh plumbing: session configuration and typed publish/subscribe/query wrappers.

Every payload goes through the message registry: publishers encode a
:class:`~laif.common.messages.Message`, subscribers and queryables decode and
validate it. An invalid payload never reaches a handler: it is dropped,
counted and logged (rate-limited), and the subscriber keeps running.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Literal, NamedTuple, TypeVar

import zenoh
from pydantic import BaseModel, ConfigDict, Field

from laif.common.errors import InvalidMessage, LaifError, OversizedPayload, SettingsError
from laif.common.messages import Message

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

JSON_ENCODING = "application/json"
#: The largest message any LAIF key carries is a model record (see ``ModelRecord.MAX_PAYLOAD_BYTES``), bytes.
MAX_MESSAGE_SIZE_BYTES = 256 * 1024 * 1024
#: A lost process's liveliness token disappears within about this long, ms (keep-alives every quarter).
LEASE_MS = 2000


class ZenohSettings(BaseModel):
    """How a process joins the Zenoh network.

    The defaults connect a client to a router on this machine (``laif router``
    or the router that ``laif launch`` starts); multicast scouting stays off
    unless asked for, so nothing joins a network by accident.
    """

    model_config = ConfigDict(extra="forbid")

    mode: Literal["client", "peer", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    config_file: Path | None = Field(
        default=None, description="A Zenoh JSON5 configuration applied first (TLS, access control...)."
    )
    max_message_size_bytes: int = Field(
        default=MAX_MESSAGE_SIZE_BYTES,
        ge=64 * 1024,
        description="Zenoh drops a received message larger than this before it reaches Python (Zenoh's own "
        "default is 1 GiB); each key's receiver bounds its payloads further.",
    )
    lease_ms: int = Field(
        default=LEASE_MS,
        ge=500,
        le=60_000,
        description="A peer silent this long is gone: its liveliness tokens vanish (Zenoh's default is 10 s).",
    )


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` from settings; the explicit settings override the file's values."""
    if settings.config_file is not None:
        if not settings.config_file.is_file():
            raise SettingsError(f"setting zenoh.config_file: no such file {settings.config_file}")
        config = zenoh.Config.from_file(str(settings.config_file))
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect:
        config.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if settings.listen:
        config.insert_json5("listen/endpoints", json.dumps(settings.listen))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    config.insert_json5("transport/link/rx/max_message_size", json.dumps(settings.max_message_size_bytes))
    config.insert_json5("transport/link/tx/lease", json.dumps(settings.lease_ms))
    return config


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session, turning Zenoh's error into one that names the settings."""
    try:
        return zenoh.open(make_config(settings))
    except zenoh.ZError as exc:
        raise SettingsError(
            f"cannot open a Zenoh session (mode={settings.mode}, connect={settings.connect}, "
            f"listen={settings.listen}): {exc}"
        ) from exc


class Selector(NamedTuple):
    """What a query asked for: the concrete key and the selector parameters (``a=1;b=2``)."""

    key: str
    parameters: str


class Counters:
    """Thread-safe named event counters (received, invalid, published, ...)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def add(self, name: str, amount: int = 1) -> None:
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + amount

    def get(self, name: str) -> int:
        with self._lock:
            return self._counts.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class RateLimitedLog:
    """Logs a warning at most once per ``interval_s`` per topic, reporting how many were suppressed."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(topic, -float("inf")) < self._interval_s:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return
            self._last[topic] = now
            suppressed = self._suppressed.pop(topic, 0)
        suffix = f" ({suppressed} similar suppressed)" if suppressed else ""
        self._logger.warning("%s%s", message, suffix)


class Bus:
    """A Zenoh session with typed declarations, shared counters and one place that undeclares everything.

    Use as a context manager: leaving it undeclares every declaration in
    reverse order (the session itself belongs to the caller).
    """

    def __init__(self, session: zenoh.Session, cell: str, logger: logging.Logger | None = None) -> None:
        self.session = session
        self.cell = cell
        self.counters = Counters()
        self.logger = logger or logging.getLogger("laif.bus")
        self._warn = RateLimitedLog(self.logger)
        self._declared: list[
            zenoh.Publisher | zenoh.Subscriber[None] | zenoh.Queryable[None] | zenoh.LivelinessToken
        ] = []

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        while self._declared:
            entity = self._declared.pop()
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # the session may already be closed
                self.logger.debug("undeclare failed: %s", exc)

    def publisher(self, key: str, drop_when_congested: bool = False) -> TypedPublisher:
        """A typed publisher; by default it blocks rather than silently dropping when the link is congested."""
        congestion = zenoh.CongestionControl.DROP if drop_when_congested else zenoh.CongestionControl.BLOCK
        publisher = self.session.declare_publisher(key, encoding=JSON_ENCODING, congestion_control=congestion)
        self._declared.append(publisher)
        return TypedPublisher(publisher, self.counters)

    def subscribe(self, key: str, model: type[M], callback: Callable[[M], None]) -> None:
        """Deliver every valid ``model`` on ``key`` to ``callback`` (in Zenoh's thread: keep it short)."""

        def on_sample(sample: zenoh.Sample) -> None:
            self.counters.add("received")
            try:
                message = model.decode(bounded_payload(sample.payload, model))
            except InvalidMessage as exc:
                self._count_invalid(exc)
                self._warn.warning(f"invalid:{key}", f"dropped a message on {sample.key_expr}: {exc}")
                return
            try:
                callback(message)
            except Exception:  # a handler bug must not kill Zenoh's delivery thread
                self.counters.add("handler_errors")
                self.logger.exception("handler for %s failed", sample.key_expr)

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def queryable(
        self,
        key: str,
        request_model: type[M] | None,
        handler: Callable[[M | None, Selector], Message],
    ) -> None:
        """Answer queries on ``key``: ``handler(request, selector)`` returns the reply message.

        ``key`` may contain wildcards; ``selector.key`` is the queried key.

        An invalid request or a handler error is answered with an error reply
        naming the problem, so the caller learns why instead of timing out.
        """

        def on_query(query: zenoh.Query) -> None:
            self.counters.add("queries")
            try:
                request = None
                if request_model is not None:
                    if query.payload is None:
                        raise InvalidMessage(request_model.__name__, "", None, "request has no payload")
                    request = request_model.decode(bounded_payload(query.payload, request_model))
                reply = handler(request, Selector(str(query.key_expr), str(query.parameters)))
            except InvalidMessage as exc:
                self._count_invalid(exc)
                self._warn.warning(f"invalid:{key}", f"rejected a query on {query.key_expr}: {exc}")
                query.reply_err(str(exc))
                return
            except Exception as exc:
                self.counters.add("handler_errors")
                self.logger.exception("query handler for %s failed", query.key_expr)
                query.reply_err(f"{type(exc).__name__}: {exc}")
                return
            query.reply(query.key_expr, reply.encode(), encoding=JSON_ENCODING)

        self._declared.append(self.session.declare_queryable(key, on_query))

    def _count_invalid(self, exc: InvalidMessage) -> None:
        self.counters.add("invalid")
        if isinstance(exc, OversizedPayload):
            self.counters.add("oversized")

    def liveliness_token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def liveliness_subscriber(self, key: str, callback: Callable[[zenoh.Sample], None], history: bool = True) -> None:
        """Report tokens on ``key`` appearing (PUT) and disappearing (DELETE) to ``callback`` (Zenoh's thread).

        With ``history`` the tokens alive at the declaration are reported too.
        """
        self._declared.append(self.session.liveliness().declare_subscriber(key, callback, history=history))

    def query(
        self,
        selector: str,
        reply_model: type[R],
        request: Message | None = None,
        timeout_s: float = 2.0,
    ) -> list[R]:
        """Every valid reply to a query; raises :class:`QueryFailed` on error replies or no reply."""
        replies: list[R] = []
        errors: list[str] = []
        # No consolidation: on a wildcard selector every service may answer on the same key.
        for reply in self.session.get(
            selector,
            payload=None if request is None else request.encode(),
            encoding=None if request is None else JSON_ENCODING,
            timeout=timeout_s,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        ):
            if reply.ok is None:
                errors.append(reply.err.payload.to_string())
                continue
            try:
                replies.append(reply_model.decode(bounded_payload(reply.ok.payload, reply_model)))
            except InvalidMessage as exc:
                errors.append(str(exc))
        if errors or not replies:
            raise QueryFailed(selector, errors or [f"no reply within {timeout_s} s"])
        return replies


def bounded_payload(payload: zenoh.ZBytes, model: type[Message]) -> bytes:
    """The bytes of ``payload``, or :class:`InvalidMessage` if it is larger than ``model`` allows.

    The size is read before the bytes are copied out of Zenoh, so an oversized
    payload costs nothing under the GIL.
    """
    size = len(payload)
    if size > model.MAX_PAYLOAD_BYTES:
        raise OversizedPayload(
            model.__name__, "", f"<{size} bytes>", f"payload of {size} bytes exceeds {model.MAX_PAYLOAD_BYTES} bytes"
        )
    return payload.to_bytes()


class QueryFailed(LaifError):
    """A query that got error replies or none."""

    def __init__(self, selector: str, errors: list[str]) -> None:
        self.selector = selector
        self.errors = errors
        super().__init__(f"query {selector} failed: {'; '.join(errors)}")


class TypedPublisher:
    """Publishes messages of one key as JSON."""

    def __init__(self, publisher: zenoh.Publisher, counters: Counters) -> None:
        self._publisher = publisher
        self._counters = counters

    def put(self, message: Message) -> None:
        self._publisher.put(message.encode())
        self._counters.add("published")


@contextmanager
def router(listen: list[str]) -> Iterator[zenoh.Session]:
    """An in-process Zenoh router listening on ``listen`` (e.g. ``["tcp/127.0.0.1:7447"]``)."""
    settings = ZenohSettings(mode="router", connect=[], listen=listen)
    with open_session(settings) as session:
        yield session


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (tests, benchmarks)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def free_loopback_endpoint() -> str:
    """A ``tcp/127.0.0.1:<port>`` endpoint on a port that was free a moment ago (tests, benchmarks)."""
    return f"tcp/127.0.0.1:{free_loopback_port()}"
