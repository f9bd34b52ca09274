"""The live view under test: a publisher of stamped messages and the viz service on a router."""

from __future__ import annotations

import base64
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_port
from laif.common.messages import CompressedImage, Message
from laif.viz.service import VizService, VizSettings
from support.bus import alive_tokens, subscribed
from support.services import ServiceThread
from support.session import make_log, session_messages
from support.waiting import wait_for

CELL = "viztest"


def now_stamped(message: Message, offset_ns: int) -> Message:
    """The message as if captured now (its stamp shifted; an image's Foxglove timestamp with it)."""
    if isinstance(message, CompressedImage):
        return CompressedImage.from_bytes(
            message.stamp_ns + offset_ns, base64.b64decode(message.data), camera=message.camera
        )
    return message.model_copy(update={"stamp_ns": message.stamp_ns + offset_ns})


class Publisher:
    """Plays a synthetic two-repetition session on the cell's keys in a loop, stamped with the current time,
    and serves the trained model of repetition 1 as the model store would."""

    def __init__(self, bus: Bus) -> None:
        self.logs = [make_log(1, np.eye(3) / 3, 1e4 * np.eye(3)), make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3)]
        self.messages = [
            (key, message)
            for key, message, kind in session_messages(self.logs, CELL, preview=True)
            if kind == "publish"
        ]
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
