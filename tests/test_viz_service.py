"""``laif viz``: the live view over a real in-process Zenoh router, checked with Foxglove's own WebSocket client.

The official TypeScript client (@foxglove/ws-protocol, tests/node) subscribes to every advertised channel and
decodes what arrives against @foxglove/schemas; the service's status, its handling of invalid input and its
shutdown are checked as for every service.
"""

from __future__ import annotations

import base64
import os
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_port
from laif.common.messages import CompressedImage, Message, ServiceStatus
from laif.viz import topics
from laif.viz.service import VizService, VizSettings
from node_clients import check_ws
from support.bus import alive_tokens, subscribed
from support.services import ServiceThread, laif_process
from support.session import make_log, session_messages
from support.waiting import wait_for

CELL = "viztest"



def now_stamped(message: Message, offset_ns: int) -> Message:
    """The message as if captured now (its stamp shifted; an image's Foxglove timestamp with it)."""
    if isinstance(message, CompressedImage):
        return CompressedImage.from_bytes(message.stamp_ns + offset_ns, base64.b64decode(message.data),
                                          camera=message.camera)
    return message.model_copy(update={"stamp_ns": message.stamp_ns + offset_ns})


class Publisher:
    """Plays a synthetic two-repetition session on the cell's keys in a loop, stamped with the current time,
    and serves the trained model of repetition 1 as the model store would."""

    def __init__(self, bus: Bus) -> None:
        self.logs = [make_log(1, np.eye(3) / 3, 1e4 * np.eye(3)), make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3)]
        self.messages = [(key, message) for key, message, kind in session_messages(self.logs, CELL, preview=True)
                         if kind == "publish"]
        self.bus = bus
        self.stop = threading.Event()
        record = self.logs[0].record
        assert record is not None
        bus.queryable(keys.MODEL.key(CELL, skill="table_curve", repetition=1), None, lambda _r, _s: record)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():
            first = self.messages[0][1].stamp_ns
            offset, started = time.time_ns() - first, time.monotonic()
            for key, message in self.messages:
                if self.stop.is_set():
                    return
                delay = (message.stamp_ns - first) / 1e9 - (time.monotonic() - started)
                if delay > 0 and self.stop.wait(delay):
                    return
                self.bus.session.put(key, now_stamped(message, offset).encode())


@pytest.fixture()
def viz(client_settings: ZenohSettings, open_bus) -> Iterator[tuple[str, Publisher, Bus]]:  # type: ignore[no-untyped-def]
    port = free_loopback_port()
    settings = VizSettings(cell=CELL, port=port, camera="cam0", zenoh=client_settings)
    with ServiceThread(VizService, settings):
        bus = open_bus(CELL)
        assert wait_for(lambda: alive_tokens(bus.session, keys.ALIVE.key(CELL, service="viz")), 10.0)
        assert wait_for(lambda: subscribed(bus.session, keys.ROBOT_STATE.key(CELL)), 10.0)
        publisher = Publisher(bus)
        publisher.thread.start()
        try:
            yield f"ws://127.0.0.1:{port}", publisher, bus
        finally:
            publisher.stop.set()
            publisher.thread.join(timeout=5)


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


def test_the_model_path_comes_from_the_store_once_a_repetition_is_trained(viz: tuple[str, Publisher, Bus]) -> None:
    _url, _publisher, bus = viz

    def details() -> dict:
        return bus.query(keys.STATUS.key(CELL, service="viz"), ServiceStatus)[0].details

    # Repetition 1's 'trained' event makes the service fetch its model: the path of repetition 2's model.
    assert wait_for(lambda: details()["models"] == ["table_curve/2"], 20.0), details()


def test_invalid_messages_are_dropped_and_counted_and_the_view_goes_on(viz: tuple[str, Publisher, Bus]) -> None:
    url, _publisher, bus = viz
    for payload in (b"not json", b'{"stamp_ns": -1}', b"{}"):
        bus.session.put(keys.ROBOT_STATE.key(CELL), payload)
    assert wait_for(lambda: bus.query(keys.STATUS.key(CELL, service="viz"), ServiceStatus)[0]
                    .counters.get("invalid", 0) >= 3, 10.0)
    assert check_ws(url, seconds=2.0, min_per_channel=1)["topics"]["/tf"]["messages"] > 0


def test_sigterm_stops_the_service_cleanly_and_a_busy_port_is_named(zenoh_endpoint: str) -> None:
    port = free_loopback_port()
    env = {"LAIF_VIZ__CELL": CELL, "LAIF_VIZ__PORT": str(port),
           "LAIF_VIZ__ZENOH": ZenohSettings(connect=[zenoh_endpoint]).model_dump_json()}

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
