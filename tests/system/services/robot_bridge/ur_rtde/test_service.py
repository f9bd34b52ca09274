"""The bridge service on the fake UR controller as a process (``python -m fakes.ur_rtde``): SIGTERM ends with
speedStop, read-only never opens the control interface."""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import tomli_w

from fakes.ur_rtde import MOTION_CALLS, START
from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    RobotCommand,
    RobotState,
    ServiceStatus,
)
from laif.services.robot_bridge.config import SERVICE_NAME
from support.services import script_process
from support.shared import REPO
from support.waiting import wait_for

#: What the receive interface records; every other recorded call needs the control interface.
RECEIVE_CALLS = {"open_receive", "receive.reconnect", "receive.disconnect"}
#: tests/, from where ``python -m fakes.ur_rtde`` runs the bridge service on the fake robot.
TESTS = REPO / "tests"


def test_sigterm_stops_the_service_with_speed_stop_and_exit_code_0(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    config = tmp_path / "bridge.toml"
    config.write_text(
        tomli_w.dumps(
            {
                "cell": "fake",
                "zenoh": {"mode": "client", "connect": [zenoh_endpoint]},
                "backend": {"type": "ur_rtde", "host": "ur-fake"},
            }
        )
    )
    calls_path = tmp_path / "calls.json"
    with script_process("-m", "fakes.ur_rtde", str(config), str(calls_path), cwd=TESTS) as process:
        bus = open_bus("fake")
        states: list[RobotState] = []
        bus.subscribe(keys.ROBOT_STATE.key("fake"), RobotState, states.append)
        assert wait_for(lambda: bool(states), 15.0), "the service published no state"
        publisher = bus.publisher(keys.TWIST.key("fake"))

        def moving_on_twists() -> bool:
            publisher.put(
                CameraTwistCommand(stamp_ns=time.time_ns(), linear_m_s=(0.03, 0.0, 0.02), angular_rad_s=(0.0, 0.0, 0.0))
            )
            return max(map(abs, states[-1].joint_velocities_rad_s)) > 0.0

        assert wait_for(moving_on_twists)
        process.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        assert process.wait(timeout=5.0) == 0
        assert time.monotonic() - signalled < 2.0
    calls = json.loads(calls_path.read_text())
    names = [name for name, _ in calls]
    speeds = [np.array(args[0]) for name, args in calls if name == "speedJ"]
    assert max(np.abs(qd).max() for qd in speeds) > 0.0, "the fake robot never moved"
    assert np.all(speeds[-1] == 0.0)
    last_motion = [name for name in names if name in MOTION_CALLS][-1]
    assert last_motion == "speedStop"
    assert names[-3:] == ["stopScript", "disconnect", "receive.disconnect"]


def test_a_read_only_service_publishes_would_be_velocities_and_never_opens_the_control_interface(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    config = tmp_path / "bridge.toml"
    config.write_text(
        tomli_w.dumps(
            {
                "cell": "fake",
                "read_only": True,
                "zenoh": {"mode": "client", "connect": [zenoh_endpoint]},
                "backend": {"type": "ur_rtde", "host": "ur-fake"},
            }
        )
    )
    calls_path = tmp_path / "calls.json"
    with script_process("-m", "fakes.ur_rtde", str(config), str(calls_path), cwd=TESTS) as process:
        bus = open_bus("fake")
        states: list[RobotState] = []
        bus.subscribe(keys.ROBOT_STATE.key("fake"), RobotState, states.append)
        assert wait_for(lambda: bool(states), 15.0), "the service published no state"
        publisher = bus.publisher(keys.TWIST.key("fake"))

        def would_move() -> bool:
            publisher.put(
                CameraTwistCommand(stamp_ns=time.time_ns(), linear_m_s=(0.03, 0.0, 0.02), angular_rad_s=(0.0, 0.0, 0.0))
            )
            command = states[-1].commanded_joint_velocities_rad_s
            return command is not None and max(map(abs, command)) > 0.01

        assert wait_for(would_move)
        assert all(state.read_only for state in states)
        assert all(
            state.joint_positions_rad == tuple(START) and not any(state.joint_velocities_rad_s) for state in states
        )
        [reply] = bus.query(
            keys.ROBOT_COMMAND.key("fake"), CommandReply, RobotCommand(stamp_ns=time.time_ns(), action="move_to")
        )
        assert not reply.ok and "read_only" in reply.message
        [status] = bus.query(keys.STATUS.key("fake", service=SERVICE_NAME), ServiceStatus)
        assert status.details["read_only"] is True and status.settings["read_only"] is True
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=5.0) == 0
    names = {name for name, _ in json.loads(calls_path.read_text())}
    assert names <= RECEIVE_CALLS, sorted(names - RECEIVE_CALLS)
