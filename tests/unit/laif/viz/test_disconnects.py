"""``laif viz``'s log of departed clients (laif.viz.disconnects): a client's errors fold into its close, other
errors stay."""

from __future__ import annotations

import logging

from laif.viz.disconnects import POLLER_LOGGER, SERVER_LOGGER, ClientDisconnects


def _shown(disconnects: ClientDisconnects, *records: tuple[str, int, str]) -> list[tuple[str, str]]:
    """What of foxglove-sdk's ``records`` (logger, level, message) the filter lets through, as (level, message)."""
    shown = []
    for name, level, message in records:
        record = logging.LogRecord(name, level, "poller.rs", 0, message, (), None)
        if disconnects.filter(record):
            shown.append((record.levelname, record.getMessage()))
    return shown


def test_a_departed_client_s_errors_fold_into_its_close_and_other_errors_stay() -> None:
    client = "127.0.0.1:40000"
    reset = f"Error sending message to client {client}: IO error: Connection reset by peer (os error 104)"
    pipe = f"Error sending message to client {client}: IO error: Broken pipe (os error 32)"
    eof = f"Error receiving from client {client}: WebSocket protocol error: Connection reset without closing handshake"
    shown = _shown(
        ClientDisconnects(),
        (SERVER_LOGGER, logging.INFO, f"Registered client {client}"),
        (POLLER_LOGGER, logging.ERROR, reset),
        *[(POLLER_LOGGER, logging.ERROR, pipe)] * 3,
        (POLLER_LOGGER, logging.ERROR, eof),
        (POLLER_LOGGER, logging.INFO, f"Connection closed by client {client}"),
        (SERVER_LOGGER, logging.INFO, f"Unregistered client {client}"),
    )
    assert shown == [
        ("INFO", f"Registered client {client}"),
        (
            "INFO",
            f"Connection closed by client {client} without a closing handshake (IO error: "
            "Connection reset by peer (os error 104); 4 queued messages not sent)",
        ),
    ]
    # A clean close is the poller's line alone; an error that does not say the client is gone stays an error.
    other = f"Error sending message to client {client}: Space limit exceeded: Message too long: 70000000 > 67108864"
    shown = _shown(
        ClientDisconnects(),
        (POLLER_LOGGER, logging.ERROR, other),
        (POLLER_LOGGER, logging.INFO, f"Connection closed by client {client}"),
        (SERVER_LOGGER, logging.INFO, f"Unregistered client {client}"),
        (SERVER_LOGGER, logging.INFO, "Unregistered client 127.0.0.1:40001"),
    )  # at the server's stop
    assert shown == [
        ("ERROR", other),
        ("INFO", f"Connection closed by client {client}"),
        ("INFO", "Unregistered client 127.0.0.1:40001"),
    ]
