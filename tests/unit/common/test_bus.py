"""The Zenoh configuration the bus builds: multicast off, the endpoints, the message size and lease bounds (no
session)."""

from __future__ import annotations

import json

from laif.common.bus import ZenohSettings, make_config
from laif.common.messages import RobotState
from laif.common.samples import sample_messages

STATE = sample_messages()["RobotState"]
assert isinstance(STATE, RobotState)


def test_config_turns_multicast_off_and_sets_endpoints() -> None:
    config = make_config(ZenohSettings(mode="client", connect=["tcp/127.0.0.1:1234"]))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234"]
    assert json.loads(config.get_json("mode")) == "client"


def test_config_bounds_message_size_and_lease() -> None:
    config = make_config(ZenohSettings(max_message_size_bytes=1_000_000, lease_ms=1500))
    assert json.loads(config.get_json("transport/link/rx/max_message_size")) == 1_000_000
    assert json.loads(config.get_json("transport/link/tx/lease")) == 1500
