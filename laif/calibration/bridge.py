"""The robot bridge as a calibration sees it: its settings file, its nominal camera mount and its kinematics
(the DH table of its ``[kinematics]`` calibration when it has one), so that a hand-eye is planned and solved
with the model the bridge computes the camera pose with."""

from __future__ import annotations

from pathlib import Path

from laif.calibration import transforms as tf
from laif.calibration.transforms import Transform
from laif.common.service import load_settings
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics


def robot_settings(path: Path | None) -> RobotBridgeSettings:
    """The robot bridge's settings from ``path`` (and the environment), as the bridge loads them."""
    return load_settings(RobotBridgeSettings, SERVICE_NAME, path)


def nominal_hand_eye(settings: RobotBridgeSettings) -> Transform:
    """The flange-from-camera transform of the settings' ``[hand_eye]``."""
    return tf.from_quat(settings.hand_eye.translation_m, settings.hand_eye.quat_wxyz)


def bridge_kinematics(settings: RobotBridgeSettings | None, hand_eye: Transform | None = None) -> UR5eKinematics:
    """The bridge's kinematics of ``settings``: its DH table (``[kinematics]``, the arm's factory calibration, when
    the bridge has one; the nominal one without settings) and ``hand_eye`` (default the nominal mount)."""
    return UR5eKinematics(hand_eye, None if settings is None else settings.kinematics.dh())
