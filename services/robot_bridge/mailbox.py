"""A single-slot, latest-wins handover between threads that never blocks the writer or a polling reader."""

from __future__ import annotations

import itertools
import threading
from typing import Generic, NamedTuple, TypeVar

T = TypeVar("T")


class Letter(NamedTuple, Generic[T]):
    """A posted value and its sequence number (1, 2, ... in posting order)."""

    seq: int
    value: T


class Mailbox(Generic[T]):
    """Holds the latest posted value; older ones are overwritten, never queued.

    Posting replaces one attribute with a new immutable :class:`Letter`, an
    atomic reference swap under the GIL, so a reader polling with
    :meth:`latest` never waits for a lock and never sees a torn value. Only
    a reader that wants to sleep until something arrives uses the event
    (:meth:`wait_newer`).
    """

    def __init__(self) -> None:
        self._letter: Letter[T] | None = None
        self._seq = itertools.count(1)
        self._posted = threading.Event()

    def post(self, value: T) -> None:
        self._letter = Letter(next(self._seq), value)
        self._posted.set()

    def latest(self) -> Letter[T] | None:
        """The latest letter, or ``None`` if nothing was posted since the last :meth:`clear`."""
        return self._letter

    def clear(self) -> None:
        self._letter = None

    def wait_newer(self, seq: int, timeout_s: float) -> Letter[T] | None:
        """The latest letter if it is newer than ``seq``, waiting up to ``timeout_s`` for one."""
        letter = self._letter
        if letter is not None and letter.seq > seq:
            return letter
        self._posted.clear()
        # A post between the check above and clear() would be missed by wait(); look again.
        letter = self._letter
        if letter is None or letter.seq <= seq:
            self._posted.wait(timeout_s)
            letter = self._letter
        return letter if letter is not None and letter.seq > seq else None
