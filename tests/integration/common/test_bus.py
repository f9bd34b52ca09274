"""Typed Zenoh plumbing through a real in-process router."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable

import pytest
import zenoh

from laif.common import keys
from laif.common.bus import Bus, QueryFailed, Selector
from laif.common.messages import CameraTwistCommand, CommandReply, Message, RepetitionCommand, RobotState
from laif.common.samples import sample_messages
from support.bus import alive_tokens, subscribed
from support.waiting import wait_for

STATE = sample_messages()["RobotState"]
assert isinstance(STATE, RobotState)

HOSTILE_PAYLOADS: list[bytes] = [
    b"",
    b"\x00\x01\x02\xff" * 64,
    b"not json at all",
    b'{"schema_version": 1}',
    STATE.encode().replace(b"0.42", b"NaN"),
    STATE.encode().replace(b"0.42", b"Infinity"),
    STATE.encode().replace(b'"joint_positions_rad":[', b'"joint_positions_rad":[0.0,'),
    STATE.encode().replace(b"0.7071068,0.7071068", b"0.9,0.9"),
    b"[" * 10000,
    b'{"a": "' + b"x" * 1_000_000 + b'"}',
]


def connected_pair(open_bus: Callable[[], Bus], key: str) -> tuple[Bus, Bus, queue.Queue[Message]]:
    """A publishing bus and a subscribing bus whose subscription has reached the publisher, and its inbox."""
    sender, receiver = open_bus(), open_bus()
    inbox: queue.Queue[Message] = queue.Queue()
    receiver.subscribe(key, RobotState, inbox.put)
    assert subscribed(sender.session, key), "subscription never matched"
    return sender, receiver, inbox


def test_subscriber_survives_a_burst_of_invalid_payloads(open_bus: Callable[[], Bus]) -> None:
    key = keys.ROBOT_STATE.key("test")
    sender, receiver, inbox = connected_pair(open_bus, key)
    invalid_before = receiver.counters.get("invalid")
    for _ in range(20):
        for payload in HOSTILE_PAYLOADS:
            sender.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    valid = STATE.model_copy(update={"stamp_ns": 123})
    sender.publisher(key).put(valid)
    assert inbox.get(timeout=5.0) == valid
    assert wait_for(lambda: receiver.counters.get("invalid") - invalid_before == 20 * len(HOSTILE_PAYLOADS))
    assert inbox.empty(), "an invalid payload reached the handler"


def test_handler_exception_is_counted_and_delivery_continues(open_bus: Callable[[], Bus]) -> None:
    key = keys.ROBOT_STATE.key("test")
    sender, receiver = open_bus(), open_bus()
    seen: list[int] = []

    def fragile(state: RobotState) -> None:
        seen.append(state.stamp_ns)
        if len(seen) == 1:
            raise RuntimeError("handler bug")

    receiver.subscribe(key, RobotState, fragile)
    publisher = sender.publisher(key)
    assert wait_for(lambda: (publisher.put(STATE), len(seen) >= 3)[1])
    assert receiver.counters.get("handler_errors") == 1


def test_queryable_answers_typed_requests_and_rejects_invalid_ones(open_bus: Callable[[], Bus]) -> None:
    server, client = open_bus(), open_bus()
    key = keys.REPETITION_COMMAND.key("test")

    def handle(request: RepetitionCommand | None, _selector: Selector) -> CommandReply:
        assert request is not None
        return CommandReply(stamp_ns=request.stamp_ns, ok=True, message=f"{request.action} {request.skill}")

    server.queryable(key, RepetitionCommand, handle)
    request = RepetitionCommand(stamp_ns=5, action="start", skill="curve")
    assert wait_for(lambda: _query_ok(client, key, request))
    [reply] = client.query(key, CommandReply, request)
    assert reply.message == "start curve"
    # A raw payload that is not a RepetitionCommand gets an error reply naming the field.
    [raw] = list(client.session.get(key, payload=b'{"action": "explode"}', timeout=2.0))
    assert raw.ok is None
    assert "invalid RepetitionCommand" in raw.err.payload.to_string()
    assert server.counters.get("invalid") == 1
    with pytest.raises(QueryFailed, match="no reply"):
        client.query(keys.REPETITION_COMMAND.key("nobody"), CommandReply, request, timeout_s=0.3)


def _query_ok(bus: Bus, key: str, request: Message) -> bool:
    try:
        bus.query(key, CommandReply, request, timeout_s=0.5)
    except QueryFailed:
        return False
    return True


def test_liveliness_token_is_visible_and_goes_away(open_bus: Callable[[], Bus]) -> None:
    owner, observer = open_bus(), open_bus()
    key = keys.ALIVE.key("test", service="fusion")

    def alive() -> list[str]:
        return alive_tokens(observer.session, keys.ALIVE.pattern("test"), 1.0)

    owner.liveliness_token(key)
    assert wait_for(lambda: alive() == [key])
    owner.close()
    assert wait_for(lambda: alive() == [])


def test_publish_is_thread_safe_and_counted(open_bus: Callable[[], Bus]) -> None:
    key = keys.ROBOT_STATE.key("test")
    sender, receiver, inbox = connected_pair(open_bus, key)
    publisher = sender.publisher(key)
    published_before = sender.counters.get("published")
    threads = [threading.Thread(target=lambda: [publisher.put(STATE) for _ in range(100)]) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sender.counters.get("published") - published_before == 400
    assert wait_for(lambda: inbox.qsize() == 400)


def test_an_oversized_payload_is_dropped_before_decoding_and_counted(open_bus: Callable[[], Bus]) -> None:
    key = keys.TWIST.key("test")
    sender, receiver = open_bus(), open_bus()
    inbox: queue.Queue[CameraTwistCommand] = queue.Queue()
    receiver.subscribe(key, CameraTwistCommand, inbox.put)
    small = CameraTwistCommand(stamp_ns=1, linear_m_s=(0.01, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.0))
    publisher = sender.publisher(key)
    assert subscribed(sender.session, key), "subscription never matched"
    publisher.put(small)
    assert wait_for(lambda: not inbox.empty())
    # A valid twist padded with spaces past the bound: JSON would decode it, the size check must not let it.
    padded = small.encode()[:-1] + b" " * CameraTwistCommand.MAX_PAYLOAD_BYTES + b"}"
    assert CameraTwistCommand.decode(padded) == small
    flood = b"[" + b"0," * 5_000_000 + b"0]"
    before = receiver.counters.snapshot()
    for payload in (padded, flood):
        sender.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_for(lambda: receiver.counters.get("oversized") - before.get("oversized", 0) == 2)
    assert receiver.counters.get("invalid") - before.get("invalid", 0) == 2
    while not inbox.empty():
        assert inbox.get() == small
