"""A Foxglove client's disconnect in the log of ``laif viz``: one INFO line, not a burst of errors.

foxglove-sdk logs through Python's logging (loggers ``foxglove.*``). When a client goes away without the
WebSocket closing handshake (a browser tab closed, an app or a laptop gone, a client killed mid-stream), its
poller logs an ERROR for the failed receive and one for every message still queued for that client (hundreds
at the view's rates), then ``Connection closed by client ADDRESS`` (INFO), and the server
``Unregistered client ADDRESS`` (INFO). A departed client is not a fault of the view, so
:class:`ClientDisconnects` folds that into the one INFO line of the close: ``Connection closed by client
ADDRESS without a closing handshake (the first error; N queued messages not sent)``. The folded records stay
visible at DEBUG. Any other error of the poller, or one that does not say the peer is gone, stays an ERROR.
"""

from __future__ import annotations

import logging
import re
import threading
from dataclasses import dataclass

#: The loggers foxglove-sdk (0.30) logs a client's errors, its close and its removal to.
POLLER_LOGGER = "foxglove.websocket.connected_client.poller"
SERVER_LOGGER = "foxglove.websocket.server"

_POLLER_ERROR = re.compile(r"^Error (?P<op>receiving from|sending message to) client (?P<client>\S+): (?P<error>.+)$")
_CLOSED = re.compile(r"^Connection closed by client (?P<client>\S+)$")
_UNREGISTERED = re.compile(r"^Unregistered client (?P<client>\S+)$")
#: What tungstenite (the SDK's WebSocket library) and the OS say when the peer's end is gone: a connection
#: ended without a close frame, reset by the peer, a write to a closed socket, and its own refusals after that.
PEER_GONE = (
    "Connection reset without closing handshake",
    "Connection reset by peer",
    "Broken pipe",
    "Trying to work with closed connection",
    "Sending after closing is not allowed",
)


@dataclass
class _Departure:
    first_error: str
    unsent: int = 0


class ClientDisconnects(logging.Filter):
    """The logging filter of foxglove-sdk's poller and server loggers described in the module docstring."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()  # the SDK logs from several runtime threads
        self._departing: dict[str, _Departure] = {}
        self._closed: set[str] = set()

    def install(self) -> None:
        """Add the filter to the SDK's loggers (once; the filter keeps per-client state of every server)."""
        for name in (POLLER_LOGGER, SERVER_LOGGER):
            logger = logging.getLogger(name)
            if self not in logger.filters:
                logger.addFilter(self)

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        with self._lock:
            if record.name == POLLER_LOGGER and record.levelno >= logging.ERROR:
                match = _POLLER_ERROR.match(message)
                if match is None or not any(gone in match["error"] for gone in PEER_GONE):
                    return True
                departure = self._departing.setdefault(match["client"], _Departure(match["error"]))
                if match["op"] == "sending message to":
                    departure.unsent += 1
                return _demote(record)
            if record.name == POLLER_LOGGER and (match := _CLOSED.match(message)) is not None:
                self._closed.add(match["client"])
                departure = self._departing.pop(match["client"], None)
                if departure is not None:
                    unsent = f"; {departure.unsent} queued messages not sent" if departure.unsent else ""
                    record.msg = f"{message} without a closing handshake ({departure.first_error}{unsent})"
                    record.args = ()
                return True
            if record.name == SERVER_LOGGER and (match := _UNREGISTERED.match(message)) is not None:
                if match["client"] in self._closed:  # the close was logged just before
                    self._closed.discard(match["client"])
                    return _demote(record)
        return True


def _demote(record: logging.LogRecord) -> bool:
    """Make ``record`` a DEBUG record; whether its logger still shows it."""
    record.levelno, record.levelname = logging.DEBUG, logging.getLevelName(logging.DEBUG)
    return logging.getLogger(record.name).isEnabledFor(logging.DEBUG)
