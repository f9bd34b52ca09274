"""The calibration's tests: the ChArUco board rendered from known camera poses, a fake cell that moves the robot, the command line run in-process."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from laif.calibration import transforms as tf
from laif.calibration.board import BoardSettings
from laif.calibration.pairs import record_pairs
from laif.calibration.plan import PlanSettings, flange_pose, plan
from laif.calibration.render import Renderer
from laif.calibration.synthetic import TRUE_HAND_EYE, board_on_table
from laif.common.reference import REFERENCE_STARTS, ZED2_HD720
from laif.services.robot_bridge.kinematics import UR5eKinematics, default_hand_eye

BOARD = BoardSettings()
NOMINAL = default_hand_eye().homogeneous


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(BOARD.board(), ZED2_HD720)


class FakeCell:
    """A robot that goes where it is told and the ZED on its flange at ``TRUE_HAND_EYE``, over the board."""

    def __init__(self, renderer: Renderer, base_from_board: tf.Transform) -> None:
        self.renderer = renderer
        self.base_from_board = base_from_board
        self.kinematics = UR5eKinematics()
        self.joints: tuple[float, ...] = REFERENCE_STARTS[0]
        self.moves: list[tuple[float, ...]] = []

    def move(self, joints: Sequence[float]) -> None:
        self.joints = tuple(joints)
        self.moves.append(self.joints)

    def read_joints(self) -> tuple[float, ...]:
        return self.joints

    def capture(self) -> np.ndarray:
        camera_from_board = tf.invert(flange_pose(self.kinematics, self.joints) @ TRUE_HAND_EYE) @ self.base_from_board
        return self.renderer.render(camera_from_board, seed=len(self.moves))


@pytest.fixture(scope="module")
def recorded(renderer: Renderer, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, FakeCell, list]:
    """The planned poses (nominal mount) recorded as a live calibration records them, into pairs.json."""
    settings = PlanSettings()
    cell = FakeCell(renderer, board_on_table(BOARD, settings.board_centre_m))
    planned = plan(settings, REFERENCE_STARTS[0], NOMINAL)
    joints = [pose.joints_rad for pose in planned.poses]
    path = record_pairs(
        joints,
        cell.move,
        cell.read_joints,
        cell.capture,
        tmp_path_factory.mktemp("pairs"),
        BOARD,
        ZED2_HD720,
        settle_s=0.0,
    )
    return path, cell, joints


def run_main(argv: list[str]) -> int:
    from laif.cli import main

    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
