"""A real in-process Zenoh router on 127.0.0.1 (multicast off) and client buses of it, as pytest fixtures.

``tests/conftest.py`` registers this module as a plugin, so every test can ask for the fixtures by name.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import ExitStack

import pytest
import zenoh

from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from support.waiting import wait_for


@pytest.fixture()
def zenoh_endpoint() -> Iterator[str]:
    """The endpoint of a running in-process router (multicast off, loopback only)."""
    endpoint = free_loopback_endpoint()
    with router([endpoint]):
        yield endpoint


@pytest.fixture()
def client_settings(zenoh_endpoint: str) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=[zenoh_endpoint])


@pytest.fixture()
def open_bus(client_settings: ZenohSettings) -> Iterator[Callable[[], Bus]]:
    """Factory of buses on fresh client sessions; all closed at teardown."""
    with ExitStack() as stack:

        def make(cell: str = "test") -> Bus:
            session: zenoh.Session = stack.enter_context(open_session(client_settings))
            return stack.enter_context(Bus(session, cell))

        yield make


def subscribed(session: zenoh.Session, key: str, timeout_s: float = 10.0) -> bool:
    """True once a subscriber to ``key`` is reachable from ``session``: a put on it would be delivered.

    ``session`` must not be the subscriber's own (a local subscriber matches at once); when it is another
    client of the router, the router knows the subscription, so every session connecting later learns of it.
    """
    publisher = session.declare_publisher(key)
    try:
        return wait_for(lambda: publisher.matching_status.matching, timeout_s)
    finally:
        publisher.undeclare()


def alive_tokens(session: zenoh.Session, key_expr: str, timeout_s: float = 0.5) -> list[str]:
    """The keys of the liveliness tokens (ready services) matching ``key_expr``, as the router knows them."""
    return [str(reply.ok.key_expr) for reply in session.liveliness().get(key_expr, timeout=timeout_s) if reply.ok]
