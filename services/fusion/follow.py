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
"""

from __future__ import annotations

import logging
import queue
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from laif.common import keys
from laif.common.bus import Bus
from laif.common.errors import InvalidMessage


class FollowedMessages:
    """The queue of the cell's messages from other sessions, declared on ``bus`` until :meth:`close`."""

    def __init__(self, bus: Bus, cell: str, logger: logging.Logger) -> None:
        self.bus = bus
        self.logger = logger
        self.queue: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        # Replayed status replies (a put, not a query).
        self.status_key = keys.STATUS.key(cell, service=keys.Service.FUSION)
        self.subscriber: Any = bus.session.declare_subscriber(
            f"laif/{cell}/**", lambda sample: self.queue.put((str(sample.key_expr), sample.payload.to_bytes())),
            allowed_origin=zenoh.Locality.REMOTE)

    def handle(self, limit: int, handlers: Mapping[keys.Topic, Callable[[Any], None]],
               before_event: Callable[[], None]) -> None:
        """Decode and hand at most ``limit`` queued messages to their topic's handler, in arrival order.

        ``before_event`` runs before each repetition event is handled. Messages of other topics are skipped; an
        invalid message, or a handler that raises, costs that message only (as with ``Bus.subscribe``).
        """
        for _ in range(limit):
            try:
                key, payload = self.queue.get_nowait()
            except queue.Empty:
                return
            topic = keys.STATUS if key == self.status_key else keys.topic_for_key(key)
            model = topic.reply if topic is keys.STATUS else None if topic is None else topic.model
            if topic is None or model is None or topic not in handlers:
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
