"""The robot bridge as a process with the simulated UR5e: it rests the robot and exits on SIGTERM."""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path

import tomli_w

from laif.common.bus import Bus
from laif.common.reference import REFERENCE_STARTS
from support.robot_bridge import CELL, BridgeClient, joint_speeds
from support.services import laif_process
from support.waiting import wait_for


def test_the_service_process_rests_the_robot_and_exits_on_sigterm(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    config = tmp_path / "robot_bridge.toml"
    config.write_text(
        tomli_w.dumps(
            {
                "cell": CELL,
                "start_joint_positions_rad": list(REFERENCE_STARTS[1]),
                "zenoh": {"mode": "client", "connect": [zenoh_endpoint]},
                "backend": {"type": "sim"},
            }
        )
    )
    with (
        (tmp_path / "robot_bridge.log").open("w") as log,
        laif_process("robot-bridge", "--config", str(config), stderr=log) as process,
    ):
        bridge = BridgeClient(open_bus(CELL))
        assert wait_for(lambda: bool(bridge.states), 15.0), "the bridge process published no state"
        bridge.stream((0.03, 0.0, 0.03), duration_s=0.3)
        assert bridge.states[-1].mode == "running" and joint_speeds(bridge.states[-1]) > 0.0
        process.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        code = process.wait(timeout=5.0)
        assert code == 0, (tmp_path / "robot_bridge.log").read_text()
        assert time.monotonic() - signalled < 2.0
        final = bridge.states[-1]
        assert final.mode == "stopped"
        assert joint_speeds(final) == 0.0
