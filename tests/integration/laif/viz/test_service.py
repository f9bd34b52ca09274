"""``laif viz``: the live view over a real in-process Zenoh router, checked with Foxglove's own WebSocket client.

The official TypeScript client (@foxglove/ws-protocol, tests/node) subscribes to every advertised channel and
decodes what arrives against @foxglove/schemas; the service's status, its handling of invalid input and its
shutdown are checked as for every service. ``laif viz`` as a command finds its cell as every tool does (the
connection options, else the one cell alive), and a client's disconnect is one INFO line of its log.
"""

from __future__ import annotations

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import ServiceStatus
from support.viz import CELL, Publisher
from support.waiting import wait_for


def test_the_model_path_comes_from_the_store_once_a_repetition_is_trained(viz: tuple[str, Publisher, Bus]) -> None:
    _url, _publisher, bus = viz

    def details() -> dict:
        return bus.query(keys.STATUS.key(CELL, service="viz"), ServiceStatus)[0].details

    # Repetition 1's 'trained' event makes the service fetch its model: the path of repetition 2's model.
    assert wait_for(lambda: details()["models"] == ["table_curve/2"], 20.0), details()
