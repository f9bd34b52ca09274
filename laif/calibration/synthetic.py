"""A synthetic cell with known answers: the board on the table, a camera with known intrinsics and distortion
on the flange at a known transform, and the images it takes (for the tests and ``laif calibrate render``)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from laif.calibration import transforms as tf
from laif.calibration.board import BoardSettings
from laif.calibration.images import write_image
from laif.calibration.pairs import PairRecord, PairsFile, save_pairs
from laif.calibration.plan import PlanSettings, flange_pose, plan
from laif.calibration.render import Renderer, intrinsics_views
from laif.calibration.transforms import Transform
from laif.common.messages import CameraIntrinsics
from laif.services.robot_bridge.kinematics import UR5eKinematics

#: The dry run's "true" mount: a few millimetres and degrees off the nominal [0, 0.035, 0.1], identity.
TRUE_HAND_EYE: Transform = tf.make(np.radians([1.5, -2.0, 2.5]), [0.004, 0.031, 0.104])


def board_on_table(board: BoardSettings, centre_m: Sequence[float]) -> Transform:
    """Base from board for a board lying face up on the table, centred at ``centre_m``, its x along base x."""
    rotation = np.diag([1.0, -1.0, -1.0])  # board z (into the board) points down
    return tf.make(rotation, np.asarray(centre_m, dtype=float) - rotation @ board.centre_m)


def write_dry_run(
    out: Path,
    board: BoardSettings,
    intrinsics: CameraIntrinsics,
    start_joints: Sequence[float],
    nominal_hand_eye: Transform,
    hand_eye: Transform = TRUE_HAND_EYE,
    plan_settings: PlanSettings | None = None,
    views: int = 15,
    seed: int = 0,
) -> dict[str, str]:
    """``out/intrinsics/view_NN.png``, ``out/hand-eye/pose_NN.png`` with ``pairs.json``, and ``out/truth.json``.

    The hand-eye poses are planned around the board with the nominal
    hand-eye, as ``laif calibrate hand-eye --plan`` plans them, and the camera
    really sits at ``hand_eye``.
    """
    renderer = Renderer(board.board(), intrinsics)
    for index, camera_from_board in enumerate(intrinsics_views(board.board(), intrinsics, views, seed=seed)):
        write_image(out / "intrinsics" / f"view_{index:02d}.png", renderer.render(camera_from_board, seed=seed + index))
    plan_settings = plan_settings or PlanSettings()
    base_from_board = board_on_table(board, plan_settings.board_centre_m)
    planned = plan(plan_settings, start_joints, nominal_hand_eye)
    joints = [pose.joints_rad for pose in planned.poses]
    kinematics = UR5eKinematics()
    records = []
    for index, q in enumerate(joints):
        camera_from_board = tf.invert(flange_pose(kinematics, q) @ hand_eye) @ base_from_board
        name = f"pose_{index:02d}.png"
        write_image(out / "hand-eye" / name, renderer.render(camera_from_board, seed=seed + 100 + index))
        records.append(PairRecord(image=name, joints_rad=q))
    save_pairs(out / "hand-eye" / "pairs.json", PairsFile(board=board, intrinsics=intrinsics, pairs=records))
    translation, quat = tf.to_quat(hand_eye)
    board_translation, board_quat = tf.to_quat(base_from_board)
    truth = {
        "intrinsics": intrinsics.model_dump(mode="json"),
        "hand_eye": {"translation_m": translation, "quat_wxyz": quat},
        "board": {"translation_m": board_translation, "quat_wxyz": board_quat},
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    return {
        "intrinsics": str(out / "intrinsics"),
        "pairs": str(out / "hand-eye" / "pairs.json"),
        "truth": str(out / "truth.json"),
    }
