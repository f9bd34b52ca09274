"""Replay follow mode's input (``follow_events = true``): the bus's messages, queued in arrival order.

One subscriber takes robot states, fingertip observations and repetition
events alike, and the fusion worker handles them in arrival order between its
steps: the robot-state clock never runs ahead of observations (or events)
that came before it, and Zenoh's delivery thread never waits for the service
lock. Remote samples only: the service's own events must not start or stop
anything.

A recorded fusion status put on the fusion's status key (``laif replay``
republishes the one listing a repetition's late arrivals just before that
repetition's ``started`` event) hands the service the live run's late-arrival
decisions, so that it applies them instead of deciding anew from the replay's
timing (see :func:`~laif.common.repetition.replayed_first_tick`).

Bounded memory, determinism kept
--------------------------------
Only the followed keys are queued (robot states, fingertip observations,
repetition events, the fusion status key), each payload bounded by its
topic's model as the bus bounds it (larger: refused, counted ``oversized``,
never copied). The queue holds at most ``max_messages`` messages and
``max_bytes`` payload bytes. When it is full, Zenoh's delivery thread
**waits** for room rather than dropping: follow mode's guarantee is that the
re-fusion sees every message of the recording in the recorded order, and
dropping the newest (or the oldest) would silently give another result than
the live run's. The wait back-pressures the replay (``laif replay``
publishes with congestion control ``BLOCK``), which then runs at fusion's
pace. Only a worker that frees no room for ``block_s`` (stuck; below Zenoh's
own 5 s before it closes a blocked link) costs a message: counted
(``follow_dropped``) and logged as an error, since the re-fusion is then no
longer the recording's.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from laif.common import keys
from laif.common.bus import Bus, RateLimitedLog, bounded_payload
from laif.common.errors import InvalidMessage
from laif.common.messages import Message

#: The topics follow mode handles (anything else on the cell is not even copied out of Zenoh).
FOLLOWED = (keys.ROBOT_STATE, keys.FINGERTIP, keys.REPETITION_EVENT, keys.STATUS)


class FollowedMessages:
    """The queue of the cell's messages from other sessions, declared on ``bus`` until :meth:`close`."""

    def __init__(
        self,
        bus: Bus,
        cell: str,
        logger: logging.Logger,
        max_messages: int = 100_000,
        max_bytes: int = 64 * 1024 * 1024,
        block_s: float = 2.0,
    ) -> None:
        self.bus = bus
        self.logger = logger
        self.max_messages = max_messages
        self.max_bytes = max_bytes
        self.block_s = block_s
        self.dropped = 0
        self._items: deque[tuple[str, keys.Topic, type[Message], bytes]] = deque()
        self._bytes = 0
        self._room = threading.Condition()
        self._topics: dict[str, tuple[keys.Topic, type[Message]] | None] = {}
        self._warn = RateLimitedLog(logger)
        # Replayed status replies (a put, not a query).
        self.status_key = keys.STATUS.key(cell, service=keys.Service.FUSION)
        self.subscriber: Any = bus.session.declare_subscriber(
            f"laif/{cell}/**", self._on_sample, allowed_origin=zenoh.Locality.REMOTE
        )

    @property
    def queued(self) -> int:
        return len(self._items)

    def _followed(self, key: str) -> tuple[keys.Topic, type[Message]] | None:
        topic = keys.STATUS if key == self.status_key else keys.topic_for_key(key)
        model = None if topic is None else topic.reply if topic is keys.STATUS else topic.model
        return None if topic is None or model is None or topic not in FOLLOWED else (topic, model)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: queue a followed message, waiting for room (see the module doc)."""
        key = str(sample.key_expr)
        if key not in self._topics:
            self._topics[key] = self._followed(key)
        followed = self._topics[key]
        if followed is None:
            return
        topic, model = followed
        try:
            payload = bounded_payload(sample.payload, model)
        except InvalidMessage as exc:
            self.bus.counters.add("invalid")
            self.bus.counters.add("oversized")
            self._warn.warning(f"oversized:{key}", f"dropped a message on {key}: {exc}")
            return
        size = len(payload)
        with self._room:
            if not self._room.wait_for(
                lambda: (
                    not self._items or (len(self._items) < self.max_messages and self._bytes + size <= self.max_bytes)
                ),
                self.block_s,
            ):
                self.dropped += 1
                self.bus.counters.add("follow_dropped")
                self._warn.warning(
                    "follow-full",
                    (
                        f"follow mode dropped a message on {key}: {len(self._items)} messages ({self._bytes} bytes) "
                        f"queued and no room for {self.block_s} s -- this re-fusion is no longer the recording's"
                    ),
                )
                return
            self._items.append((key, topic, model, payload))
            self._bytes += size

    def handle(
        self, limit: int, handlers: Mapping[keys.Topic, Callable[[Any], None]], before_event: Callable[[], None]
    ) -> None:
        """Decode and hand at most ``limit`` queued messages to their topic's handler, in arrival order.

        ``before_event`` runs before each repetition event is handled. Messages of other topics are skipped; an
        invalid message, or a handler that raises, costs that message only (as with ``Bus.subscribe``).
        """
        with self._room:
            batch = [self._items.popleft() for _ in range(min(limit, len(self._items)))]
            self._bytes -= sum(len(item[3]) for item in batch)
            if batch:
                self._room.notify_all()
        for key, topic, model, payload in batch:
            if topic not in handlers:
                continue
            self.bus.counters.add("received")
            try:
                message = model.decode(payload)
            except InvalidMessage as exc:
                self.bus.counters.add("invalid")
                self.logger.debug("dropped a message on %s: %s", key, exc)
                continue
            if topic is keys.REPETITION_EVENT:
                before_event()
            try:
                handlers[topic](message)
            except Exception:  # like Bus.subscribe: a handler bug drops the message, not the service
                self.bus.counters.add("handler_errors")
                self.logger.exception("handler for %s failed", key)

    def close(self) -> None:
        self.subscriber.undeclare()
        with self._room:  # a delivery waiting for room gives up at once
            self.max_messages = self.max_bytes = 1 << 62
            self._room.notify_all()
