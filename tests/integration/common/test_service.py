"""The service skeleton in a thread of the test process against a real router: everything undeclared when it
stops."""

from __future__ import annotations

import os
from collections.abc import Callable

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from support.bus import alive_tokens
from support.echo_service import EchoService, EchoSettings
from support.services import ServiceThread
from support.waiting import wait_for


def test_in_thread_service_undeclares_everything_when_stopped(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    settings = EchoSettings(cell="thread", zenoh=client_settings)
    service = ServiceThread(EchoService, settings)
    observer = open_bus("thread")
    key = keys.ALIVE.key("thread", service="echo")
    assert wait_for(lambda: bool(alive_tokens(observer.session, key)))
    assert service.stop(2.0) == 0
    assert not alive_tokens(observer.session, key)
    assert not os.environ.get("LAIF_ECHO__SUFFIX")
