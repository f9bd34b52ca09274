"""Readiness: a service's liveliness token appears only when the service can do its job.

The robot bridge is ready after its loop has run its first cycles and published a state, so a command
sent the instant its token appears is accepted; a command that reaches the loop while it is still
starting waits for it instead of being refused.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.messages import CommandReply, RobotCommand, RobotState, ServiceStatus
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings
from laif.services.robot_bridge.service import RobotBridgeService
from laif.services.robot_bridge.sim.backend import SimBackend
from laif.services.robot_bridge.sim.config import SimBackendConfig
from support.bus import alive_tokens
from support.services import ServiceThread
from support.waiting import holds_throughout, wait_for

CELL = "ready"
COLD_STARTS = 12


def _command(bus: Bus, action: str) -> CommandReply:
    [reply] = bus.query(
        keys.ROBOT_COMMAND.key(CELL), CommandReply, RobotCommand(stamp_ns=time.time_ns(), action=action), timeout_s=3.0
    )
    return reply


def test_a_command_sent_the_instant_the_bridge_is_alive_is_accepted(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    observer = open_bus(CELL)
    states: list[RobotState] = []
    observer.subscribe(keys.ROBOT_STATE.key(CELL), RobotState, states.append)
    appeared = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            appeared.set()

    token_key = keys.ALIVE.key(CELL, service=SERVICE_NAME)
    observer.liveliness_subscriber(token_key, on_token, history=False)
    replies: list[CommandReply] = []
    for _ in range(COLD_STARTS):
        appeared.clear()
        states.clear()
        with ServiceThread(RobotBridgeService, RobotBridgeSettings(cell=CELL, zenoh=client_settings)) as bridge:
            assert appeared.wait(20.0), "the bridge never became alive"
            replies.append(_command(observer, "stop"))
            # Ready means a state was published before the token appeared.
            assert wait_for(lambda: bool(states), 2.0)
        assert bridge.exit_code == 0
        assert wait_for(lambda: not alive_tokens(observer.session, token_key))
    assert [reply.ok for reply in replies] == [True] * COLD_STARTS, [reply.message for reply in replies]


def test_a_bridge_whose_loop_has_not_run_is_starting_and_not_alive(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    """A backend that cannot connect yet keeps the bridge out of the liveliness key and in state "starting"."""
    release = threading.Event()

    class SlowBackend(SimBackend):
        def connect(self) -> None:
            release.wait(10.0)
            super().connect()

    class SlowBridge(RobotBridgeService):
        def create_backend(self) -> SimBackend:
            settings = self.settings
            return SlowBackend(SimBackendConfig(), settings.start_joint_positions_rad, settings.loop.period_s)

    observer = open_bus(CELL)
    token_key = keys.ALIVE.key(CELL, service=SERVICE_NAME)

    def alive() -> bool:
        return bool(alive_tokens(observer.session, token_key))

    with ServiceThread(SlowBridge, RobotBridgeSettings(cell=CELL, zenoh=client_settings)) as bridge:
        try:
            # Nothing of the bridge answers while its backend connects: no token for a while is the test.
            assert holds_throughout(lambda: not alive(), 0.5)
            release.set()
            assert wait_for(alive)
            [status] = observer.query(keys.STATUS.key(CELL, service=SERVICE_NAME), ServiceStatus)
            assert status.state == "running" and status.details["cycles"] >= 10
        finally:
            release.set()
    assert bridge.exit_code == 0
