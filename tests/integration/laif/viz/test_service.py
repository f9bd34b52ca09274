"""``laif viz`` over a real in-process Zenoh router: the model path comes from the store once a repetition is
trained."""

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
