"""The lab's Zenoh security on loopback: authentication (mTLS, passwords) and access control per identity.

The router runs the lab's own credential (``laif certs`` output, the ``secrets`` fixture); every client is a
service's credential, so what each identity may publish, query and reach is the lab's real policy.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from laif.bench.faults.attacks import client_config
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session
from laif.common.messages import CameraTwistCommand, CommandReply, RobotCommand, RobotState, ServiceStatus
from laif.viz.service import VizService, VizSettings
from support.bus import alive_tokens, subscribed
from support.robot import robot_state
from support.services import ServiceThread
from support.waiting import wait_for

pytest.importorskip("cryptography")


# -- authentication and access control, on loopback ------------------------------------------------


@pytest.fixture(scope="module")
def secure_router(secrets: Path) -> Iterator[tuple[str, str]]:
    """The lab's router config (mTLS, passwords, access control) on two free loopback ports."""
    tcp = free_loopback_endpoint()
    tls = "tls/" + free_loopback_endpoint().split("/", 1)[1]
    # What a lab installs: the router's self-contained credential (its dictionary next to it).
    settings = ZenohSettings(
        mode="router", connect=[], listen=[tcp, tls], config_file=secrets / "credentials" / "router.json5"
    )
    with open_session(settings):
        yield tcp, tls


def client(secrets: Path, identity: str, endpoint: str) -> ZenohSettings:
    """A client with the identity's credential, the one file its service gets."""
    return ZenohSettings(mode="client", connect=[endpoint], config_file=secrets / "credentials" / f"{identity}.json5")


def twist(sender: str) -> CameraTwistCommand:
    return CameraTwistCommand(
        stamp_ns=time.time_ns(),
        frame_id="base",
        linear_m_s=(0.0, 0.0, 0.0),
        angular_rad_s=(0.0, 0.0, 0.1),
        sender=sender,
    )


def test_only_the_viewpoint_sends_twists_and_only_the_operator_commands_the_robot(
    secrets: Path, secure_router: tuple[str, str]
) -> None:
    tcp, tls = secure_router
    cell = "acltest"
    received: list[CameraTwistCommand] = []
    with open_session(client(secrets, "robot-bridge", tcp)) as robot, Bus(robot, cell) as robot_bus:
        robot_bus.subscribe(keys.TWIST.key(cell), CameraTwistCommand, received.append)
        robot_bus.queryable(
            keys.ROBOT_COMMAND.key(cell), RobotCommand, lambda _c, _s: CommandReply(stamp_ns=time.time_ns(), ok=True)
        )
        outcomes = {}
        for identity, endpoint in (
            ("viewpoint", tcp),
            ("perception", tls),
            ("fusion", tcp),
            ("operator", tcp),
            ("perception", tcp),
        ):
            sender = f"{identity}-{endpoint[:3]}"
            with open_session(client(secrets, identity, endpoint)) as session, Bus(session, cell) as bus:
                publisher = bus.publisher(keys.TWIST.key(cell))
                # Bounded waits, not asserted: twists the router lets through reach the robot at once; for the
                # others, no twist arriving in that time is the outcome.
                subscribed(session, keys.TWIST.key(cell), timeout_s=0.3)
                for _ in range(5):
                    publisher.put(twist(sender))
                wait_for(lambda sender=sender: sum(t.sender == sender for t in received) == 5, 0.3)
                request = RobotCommand(stamp_ns=time.time_ns(), action="stop")
                replies = list(session.get(keys.ROBOT_COMMAND.key(cell), payload=request.encode(), timeout=0.5))
                outcomes[sender] = (sum(t.sender == sender for t in received), sum(r.ok is not None for r in replies))
    assert outcomes == {
        "viewpoint-tcp": (5, 0),
        "perception-tls": (0, 0),
        "fusion-tcp": (0, 0),
        "operator-tcp": (0, 1),
        # perception without its certificate (not over TLS) is nobody: nothing at all.
        "perception-tcp": (0, 0),
    }


def test_clients_without_credentials_or_certificate_cannot_connect(
    secrets: Path, secure_router: tuple[str, str]
) -> None:
    tcp, tls = secure_router
    for identity, endpoint, password, certificate in (
        (None, tcp, True, True),
        (None, tls, True, True),
        ("perception", tls, False, True),
        ("perception", tls, True, False),
    ):
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(secrets, identity, endpoint, password, certificate))
    wrong = client_config(secrets, "viewpoint", tcp)
    wrong.insert_json5("transport/auth/usrpwd/password", '"not-the-password"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(wrong)


def test_perception_reads_the_robot_state(secrets: Path, secure_router: tuple[str, str]) -> None:
    tcp, tls = secure_router
    cell = "acltest2"
    states: list[RobotState] = []
    with (
        open_session(client(secrets, "perception", tls)) as gpu,
        Bus(gpu, cell) as gpu_bus,
        open_session(client(secrets, "robot-bridge", tcp)) as robot,
        Bus(robot, cell) as robot_bus,
    ):
        gpu_bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, states.append)
        publisher = robot_bus.publisher(keys.ROBOT_STATE.key(cell))
        assert subscribed(robot, keys.ROBOT_STATE.key(cell))
        for _ in range(3):
            publisher.put(robot_state(time.time_ns(), np.array([0.3, 0.1, 0.5]), np.eye(3), mode="idle"))
        assert wait_for(lambda: len(states) >= 3)
    assert len(states) == 3


def test_the_live_view_runs_as_the_operator(secrets: Path, secure_router: tuple[str, str]) -> None:
    """laif experiment --viz hands laif viz the operator's identity: it reads the cell, declares its token and
    answers its status; the monitor sees both."""
    tcp, _tls = secure_router
    cell = "acltest3"
    settings = VizSettings(cell=cell, port=0, zenoh=client(secrets, "operator", tcp))
    with (
        ServiceThread(VizService, settings),
        open_session(client(secrets, "monitor", tcp)) as monitor,
        Bus(monitor, cell) as monitor_bus,
        open_session(client(secrets, "robot-bridge", tcp)) as robot,
        Bus(robot, cell) as robot_bus,
    ):
        assert wait_for(lambda: alive_tokens(monitor, keys.ALIVE.key(cell, service="viz")), 10.0)
        publisher = robot_bus.publisher(keys.ROBOT_STATE.key(cell))
        assert subscribed(robot, keys.ROBOT_STATE.key(cell))

        def logged_transforms() -> int:
            publisher.put(robot_state(time.time_ns(), np.array([0.3, 0.1, 0.5]), np.eye(3), mode="idle"))
            status = monitor_bus.query(keys.STATUS.key(cell, service="viz"), ServiceStatus)[0]
            return int(status.details["logged"]["/tf"])

        assert wait_for(lambda: logged_transforms() > 0, 10.0)
