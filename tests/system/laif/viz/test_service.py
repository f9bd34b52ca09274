"""``laif viz``: the live view over a real in-process Zenoh router, checked with Foxglove's own WebSocket client.

The official TypeScript client (@foxglove/ws-protocol, tests/node) subscribes to every advertised channel and
decodes what arrives against @foxglove/schemas; the service's status, its handling of invalid input and its
shutdown are checked as for every service. ``laif viz`` as a command finds its cell as every tool does (the
connection options, else the one cell alive), and a client's disconnect is one INFO line of its log.
"""

from __future__ import annotations

import base64
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_port
from laif.common.messages import ServiceStatus
from laif.viz import topics
from laif.viz.disconnects import POLLER_LOGGER
from support.bus import alive_tokens, subscribed
from support.node_clients import check_ws
from support.services import laif_process
from support.viz import CELL, Publisher
from support.waiting import wait_for


def test_sigterm_stops_the_service_cleanly_and_a_busy_port_is_named(zenoh_endpoint: str) -> None:
    port = free_loopback_port()
    env = {
        "LAIF_VIZ__CELL": CELL,
        "LAIF_VIZ__PORT": str(port),
        "LAIF_VIZ__ZENOH": ZenohSettings(connect=[zenoh_endpoint]).model_dump_json(),
    }

    with laif_process("viz", env={**os.environ, **env}, stderr=subprocess.PIPE, text=True) as first:
        assert wait_for(lambda: _accepts(port), 30.0)
        with laif_process("viz", env={**os.environ, **env}, stderr=subprocess.PIPE, text=True) as second:
            _, error = second.communicate(timeout=30)
            assert second.returncode == 1 and f"port={port}" in error and "viz.port" in error
            assert "Traceback" not in error  # the half-started service shuts down cleanly
        first.send_signal(signal.SIGTERM)
        _, log = first.communicate(timeout=30)
        assert first.returncode == 0 and "stopped" in log


def _accepts(port: int) -> bool:
    with socket.socket() as probe:
        probe.settimeout(0.2)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def alive_cell(open_bus, name: str = CELL) -> Bus:  # type: ignore[no-untyped-def]
    """A bus on cell ``name``, which is alive on the router (a service's liveliness token)."""
    bus = open_bus(name)
    bus.liveliness_token(keys.ALIVE.key(name, service="fusion"))
    return bus


def view_ready(bus: Bus) -> None:
    """Wait until ``laif viz`` on CELL is ready and subscribed."""
    assert wait_for(lambda: alive_tokens(bus.session, keys.ALIVE.key(CELL, service="viz")), 30.0)
    assert wait_for(lambda: subscribed(bus.session, keys.ROBOT_STATE.key(CELL)), 10.0)


def seen_by_a_client(port: int, bus: Bus, log: list[str], seconds: float, min_per_channel: int) -> dict:  # type: ignore[type-arg]
    """Foxglove's client's report (check_ws) of the synthetic session, played once the client is connected: it
    sees all of repetition 1 whatever the machine's load (the loop then pauses for seconds)."""
    with ThreadPoolExecutor(max_workers=1) as pool:
        checked = pool.submit(check_ws, f"ws://127.0.0.1:{port}", seconds, min_per_channel)
        assert wait_for(lambda: any("Registered client" in line for line in log), 60.0)
        publisher = Publisher(bus)
        publisher.thread.start()
        try:
            return checked.result(timeout=seconds + 90.0)
        finally:
            publisher.stop.set()
            publisher.thread.join(timeout=5)


@contextmanager
def viz_command(*args: str, port: int) -> Iterator[tuple[subprocess.Popen[str], list[str]]]:
    """``laif viz ARGS`` on ``port`` as a process (killed if the test does not stop it) and its log lines, read
    as they come so that a test can wait for one."""
    with laif_process(
        "viz", *args, env={**os.environ, "LAIF_VIZ__PORT": str(port)}, stderr=subprocess.PIPE, text=True
    ) as process:
        lines: list[str] = []

        def read() -> None:
            for line in process.stderr:  # type: ignore[union-attr]
                lines.append(line)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            yield process, lines
        finally:
            if process.poll() is None:
                process.kill()
            process.wait()
            reader.join(timeout=5)


def vanishing_client(port: int) -> None:
    """A client that connects and goes away without the closing handshake, the server's greeting unread (a reset,
    as from a closed browser tab or a killed app)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5.0) as sock:
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall(
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n".encode()
        )
        assert b" 101 " in sock.recv(4096).split(b"\r\n", 1)[0]
        time.sleep(0.5)  # the server info and the advertisements arrive, unread
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


def disconnect_lines(log: str) -> dict[str, list[str]]:
    """Per client address that connected: the log's lines naming it, but its connection's."""
    clients = re.findall(r"Registered client (\S+)", log)
    return {
        client: [line for line in log.splitlines() if client in line and "Registered client" not in line]
        for client in clients
    }


def test_the_command_shows_the_only_cell_alive_and_a_client_s_disconnect_is_one_info_line(
    zenoh_endpoint: str, open_bus
) -> None:  # type: ignore[no-untyped-def]
    port, bus = free_loopback_port(), alive_cell(open_bus)
    with viz_command("--connect", zenoh_endpoint, port=port) as (viz, lines):
        view_ready(bus)
        report = seen_by_a_client(port, bus, lines, seconds=5.0, min_per_channel=1)  # it closes as the app does
        assert {t.topic for t in topics.VIZ_TOPICS} <= {
            topic for topic, entry in report["topics"].items() if entry["messages"] > 0
        }, report["topics"]
        vanishing_client(port)
        time.sleep(0.5)  # the server notices the reset
        viz.send_signal(signal.SIGTERM)
        assert viz.wait(timeout=30) == 0
    log = "".join(lines)
    assert f"showing cell {CELL} (the only one alive on the router)" in log
    assert " ERROR " not in log, log
    departures = disconnect_lines(log)
    assert len(departures) == 2, log
    for client, client_lines in departures.items():
        assert len(client_lines) == 1, client_lines
        assert f"INFO {POLLER_LOGGER}: Connection closed by client {client}" in client_lines[0], client_lines
    assert "without a closing handshake" in departures[list(departures)[1]][0]


def test_the_command_names_the_cells_alive_and_shows_the_one_its_cell_option_names(
    zenoh_endpoint: str, open_bus
) -> None:  # type: ignore[no-untyped-def]
    port, bus = free_loopback_port(), alive_cell(open_bus)
    alive_cell(open_bus, "other")
    refused = subprocess.run(
        [sys.executable, "-m", "laif", "viz", "--connect", zenoh_endpoint],
        env={**os.environ, "LAIF_VIZ__PORT": str(port)},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert refused.returncode == 1
    assert f"several cells alive (other, {CELL}): choose one with --cell" in refused.stderr
    with viz_command("--connect", zenoh_endpoint, "--cell", CELL, port=port) as (viz, lines):
        view_ready(bus)
        assert seen_by_a_client(port, bus, lines, seconds=2.0, min_per_channel=0)["topics"]["/tf"]["messages"] > 0
        viz.send_signal(signal.SIGTERM)
        assert viz.wait(timeout=30) == 0
    assert f"cell {CELL})" in "".join(lines)


def test_a_bad_cell_option_is_named() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "laif", "viz", "--cell", "a/b", "--connect", "tcp/127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1
    assert "setting viz.cell = 'a/b' (--cell)" in result.stderr and "Traceback" not in result.stderr


def test_foxglove_s_client_receives_and_decodes_every_channel(viz: tuple[str, Publisher, Bus]) -> None:
    url, _publisher, bus = viz
    report = check_ws(url, seconds=4.0, min_per_channel=1)
    expected = {t.topic: t.schema for t in topics.VIZ_TOPICS}
    received = {topic: entry["schema"] for topic, entry in report["topics"].items() if entry["messages"] > 0}
    assert expected.items() <= received.items(), report["topics"]
    for topic in expected:
        entry = report["topics"][topic]
        assert entry["decoded"] == entry["messages"] and entry["failed"] == 0, (topic, entry)
    status = bus.query(keys.STATUS.key(CELL, service="viz"), ServiceStatus)[0]
    assert status.details["logged"]["/tf"] > 0 and status.details["latency_ms_p50"] is not None
    assert status.details["published_hz"]["/tf"] <= 31.0  # the transforms' rate limit (30 Hz on the data clock)
    assert status.counters.get("model_fetch_failed", 0) == 0


def test_invalid_messages_are_dropped_and_counted_and_the_view_goes_on(viz: tuple[str, Publisher, Bus]) -> None:
    url, _publisher, bus = viz
    for payload in (b"not json", b'{"stamp_ns": -1}', b"{}"):
        bus.session.put(keys.ROBOT_STATE.key(CELL), payload)
    assert wait_for(
        lambda: bus.query(keys.STATUS.key(CELL, service="viz"), ServiceStatus)[0].counters.get("invalid", 0) >= 3, 10.0
    )
    assert check_ws(url, seconds=2.0, min_per_channel=1)["topics"]["/tf"]["messages"] > 0
