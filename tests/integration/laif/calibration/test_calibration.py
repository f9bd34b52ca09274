"""A live calibration: the robot moved through the plan over a router, the images rendered from its poses, the
result written."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from laif.calibration import transforms as tf
from laif.calibration.pairs import load_pairs
from laif.calibration.plan import flange_pose
from laif.calibration.render import Renderer
from laif.calibration.synthetic import TRUE_HAND_EYE, board_on_table
from laif.common.bus import Bus
from laif.common.messages import RobotState
from laif.common.reference import ZED2_HD720
from laif.services.robot_bridge.kinematics import UR5eKinematics
from support.calibration import BOARD, run_main

# -- the live path: the real robot bridge (simulated UR5e) over Zenoh, a camera that renders what it sees ----------


class RenderingCamera:
    """Stands in for the ZED: renders the board from the robot's newest joints (its own Zenoh subscription)."""

    def __init__(self, renderer: Renderer, bus: Bus, cell: str, base_from_board: tf.Transform) -> None:
        from laif.common import keys

        self.renderer = renderer
        self.base_from_board = base_from_board
        self.kinematics = UR5eKinematics()
        self.intrinsics = ZED2_HD720
        self.joints: tuple[float, ...] | None = None
        self.captures = 0
        bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, self._on_state)

    def _on_state(self, state: RobotState) -> None:
        self.joints = state.joint_positions_rad

    def capture(self) -> np.ndarray:
        assert self.joints is not None
        self.captures += 1
        camera_from_board = tf.invert(flange_pose(self.kinematics, self.joints) @ TRUE_HAND_EYE) @ self.base_from_board
        return self.renderer.render(camera_from_board, seed=self.captures)

    def close(self) -> None:
        pass


def test_a_live_calibration_moves_the_robot_through_the_plan_and_writes_the_result(
    renderer: Renderer,
    tmp_path: Path,
    zenoh_endpoint: str,
    open_bus: Callable[[str], Bus],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from laif.calibration import live
    from laif.client.operator import ROBOT_BRIDGE, OperatorClient
    from laif.common.service import load_settings
    from laif.services.robot_bridge.config import RobotBridgeSettings
    from laif.services.robot_bridge.service import RobotBridgeService
    from support.services import ServiceThread
    from support.waiting import wait_for

    cell = "caltest"
    settings = tmp_path / "robot_bridge.toml"
    settings.write_text(
        f'cell = "{cell}"\n\n[zenoh]\nconnect = ["{zenoh_endpoint}"]\n\n[backend]\ntype = "sim"\n\n'
        "[loop]\nspeedj_acceleration_rad_s2 = 20.0\n\n"
        "[limits]\njoint_speed_rad_s = 3.0\njoint_acceleration_rad_s2 = 12.0\n\n"
        "[hand_eye]\n# nominal\ntranslation_m = [0.0, 0.035, 0.1]\nquat_wxyz = [1.0, 0.0, 0.0, 0.0]\n"
    )
    bridge = load_settings(RobotBridgeSettings, "robot-bridge", settings)
    board = board_on_table(BOARD, (0.27, 0.15, 0.0))
    camera = RenderingCamera(renderer, open_bus(cell), cell, board)
    monkeypatch.setattr(live, "open_camera", lambda perception, cell_name: camera)
    with ServiceThread(RobotBridgeService, bridge):
        watcher = OperatorClient(open_bus(cell))
        assert wait_for(lambda: ROBOT_BRIDGE in watcher.alive(), 30.0)
        code = run_main(
            [
                "calibrate",
                "hand-eye",
                "--live",
                "--yes",
                "--record",
                str(tmp_path / "recorded"),
                "--perception",
                str(tmp_path / "perception.toml"),
                "--settings",
                str(settings),
                "--connect",
                zenoh_endpoint,
                "--poses",
                "6",
                "--speed-scale",
                "1.0",
                "--settle-s",
                "0.05",
                "--write",
                str(settings),
                "--json",
            ]
        )
        captured = capsys.readouterr()
        assert code == 0, captured.err
        # Back at the start configuration.
        final = watcher.latest_state()
        assert final is not None and np.allclose(final.joint_positions_rad, bridge.start_joint_positions_rad, atol=2e-3)
    report = json.loads(captured.out)
    assert report["pairs"] == 6 and report["pairs_used"] == 6 and camera.captures == 7  # the first view finds the board
    recorded = load_pairs(tmp_path / "recorded" / "pairs.json")
    assert len(recorded.pairs) == 6 and all((tmp_path / "recorded" / p.image).is_file() for p in recorded.pairs)
    hand_eye = load_settings(RobotBridgeSettings, "robot-bridge", settings).hand_eye
    distance, angle = tf.difference(tf.from_quat(hand_eye.translation_m, hand_eye.quat_wxyz), TRUE_HAND_EYE)
    assert distance < 1e-3 and angle < 0.1, (distance, angle)
    assert "# nominal" not in settings.read_text() and 'type = "sim"' in settings.read_text()
