"""``laif operator`` as an operator uses it: the command line against the real services, the jog in tmux."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from laif.client.operator import FUSION, ROBOT_BRIDGE, OperatorClient
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.geometry import quat_wxyz_to_matrix
from laif.common.messages import CameraTwistCommand, RobotState
from laif.common.reference import REFERENCE_STARTS
from laif.services.fusion.service import FusionService
from laif.services.fusion.settings import FusionSettings
from laif.services.robot_bridge.config import RobotBridgeSettings
from laif.services.robot_bridge.service import RobotBridgeService
from laif.tools.jog import DEAD_MAN_S
from support.services import ServiceThread
from support.waiting import holds_throughout, wait_for

CELL = "consoletest"


@pytest.fixture()
def cell(tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]) -> Iterator[OperatorClient]:
    """A ready robot bridge (simulated UR5e) and fusion service, and a client of them."""
    fusion = FusionSettings(
        cell=CELL, skill="curve", store_dir=tmp_path / "models", zenoh=client_settings, end={"hand_lost_s": 0.0}
    )
    with (
        ServiceThread(RobotBridgeService, RobotBridgeSettings(cell=CELL, zenoh=client_settings)),
        ServiceThread(FusionService, fusion),
    ):
        client = OperatorClient(open_bus(CELL), "curve")
        assert wait_for(lambda: {FUSION, ROBOT_BRIDGE} <= client.alive(), 30.0), client.alive()
        yield client


def console(endpoint: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "laif", "operator", *args, "--connect", endpoint, "--cell", CELL],
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
        check=False,
    )


def test_status_moves_and_repetitions_from_the_command_line(cell: OperatorClient, zenoh_endpoint: str) -> None:
    status = console(zenoh_endpoint, "status")
    assert status.returncode == 0, status.stderr
    assert "fusion         ready" in status.stdout and "robot-bridge   ready" in status.stdout
    assert "robot: sim backend, mode " in status.stdout and "joints (rad)" in status.stdout, status.stdout

    moved = console(zenoh_endpoint, "move-to", "2")
    assert moved.returncode == 0, moved.stderr
    state = cell.latest_state()
    assert state is not None and np.allclose(state.joint_positions_rad, REFERENCE_STARTS[1], atol=1e-3)

    bad = console(zenoh_endpoint, "move-to", "7")
    assert bad.returncode == 1 and bad.stderr.strip().startswith("laif operator: error: move-to 7: say 1, 2 or 3")

    started = console(zenoh_endpoint, "start")  # the skill is the fusion service's
    assert started.returncode == 0 and "started repetition 1 (skill curve)" in started.stdout
    assert console(zenoh_endpoint, "abort").returncode == 0
    refused = console(zenoh_endpoint, "stop")
    assert refused.returncode == 1 and "no repetition is running" in refused.stderr

    assert console(zenoh_endpoint, "stop-robot").returncode == 0
    assert wait_for(lambda: (s := cell.latest_state()) is not None and s.mode == "stopped", 5.0)
    assert console(zenoh_endpoint, "resume").returncode == 0
    assert wait_for(lambda: (s := cell.latest_state()) is not None and s.mode != "stopped", 5.0)


def tmux(*args: str) -> str:
    return subprocess.run(["tmux", *args], capture_output=True, text=True, check=True, timeout=10).stdout


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed: the jog test types into it")
def test_jog_in_a_terminal_moves_the_camera_while_a_key_is_held_and_stops_when_it_is_not(
    cell: OperatorClient, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    jogs: list[CameraTwistCommand] = []
    open_bus(CELL).subscribe(keys.JOG.key(CELL), CameraTwistCommand, jogs.append)
    cell.move_to(REFERENCE_STARTS[0])
    session = f"laif-jog-{time.monotonic_ns()}"
    command = f"{sys.executable} -m laif operator jog --speed 0.05 --connect {zenoh_endpoint} --cell {CELL}; sleep 30"
    # The viewpoint publishes a zero twist at every robot state outside a repetition: the jog must win.
    viewpoint = open_bus(CELL).publisher(keys.TWIST.key(CELL))
    done = threading.Event()

    def zero_twists() -> None:
        while not done.wait(0.002):
            viewpoint.put(
                CameraTwistCommand(
                    stamp_ns=time.time_ns(), frame_id="base", linear_m_s=(0.0, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.0)
                )
            )

    threading.Thread(target=zero_twists, daemon=True).start()
    tmux("new-session", "-d", "-s", session, "-x", "160", "-y", "20", command)
    try:
        assert wait_for(lambda: "speed 0.050 m/s" in tmux("capture-pane", "-p", "-t", session), 30.0), tmux(
            "capture-pane", "-p", "-t", session
        )
        before = cell.latest_state()
        assert before is not None
        # Hold "s" (back along the optical axis: up and away from the table, clear of the height limit) for 1 s:
        # the terminal's key repeat, every 30 ms.
        held = time.monotonic()
        while time.monotonic() - held < 1.0:
            tmux("send-keys", "-t", session, "s")
            time.sleep(0.03)
        during = cell.latest_state()
        assert during is not None and "MOVING" in tmux("capture-pane", "-p", "-t", session)
        # Let go: the dead-man stops it within DEAD_MAN_S plus the robot's deceleration.
        assert wait_for(lambda: still(cell.latest_state()), DEAD_MAN_S + 0.5)
        after = cell.latest_state()
        assert after is not None and holds_throughout(lambda: still(cell.latest_state()), 0.5)
        moved = np.array(after.camera_position_m) - np.array(before.camera_position_m)
        axis = quat_wxyz_to_matrix(np.array(before.camera_quat_wxyz))[:, 2]
        assert 0.02 < -moved @ axis < 0.07  # 0.05 m/s for about 1 s (ramp up and down)
        assert np.linalg.norm(moved - (moved @ axis) * axis) < 0.005  # and nothing sideways
        tmux("send-keys", "-t", session, "q")
        # Leaving publishes a zero twist, and nothing after it.
        assert wait_for(
            lambda: (
                bool(jogs)
                and jogs[-1].linear_m_s == (0.0, 0.0, 0.0)
                and holds_throughout(lambda: jogs[-1].linear_m_s == (0.0, 0.0, 0.0), 3 * DEAD_MAN_S)
            ),
            5.0,
        )
        count = len(jogs)
        assert holds_throughout(lambda: len(jogs) == count, 0.3)
        assert cell.status(ROBOT_BRIDGE).counters.get("twists_overridden_by_jog", 0) > 100
    finally:
        done.set()
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True, check=False)  # may be gone


def still(state: RobotState | None) -> bool:
    return state is not None and max(map(abs, state.joint_velocities_rad_s)) < 1e-3
