"""Robot states as the robot bridge publishes them, built from a camera pose."""

from __future__ import annotations

import numpy as np

from laif.common.geometry import matrix_to_quat_wxyz
from laif.common.messages import RobotState
from laif.common.scene import circling_camera_pose


def robot_state(stamp_ns: int, position: np.ndarray, rotation: np.ndarray, mode: str = "running") -> RobotState:
    """A robot state of a camera at ``position`` (3,) with world-from-camera ``rotation`` (3, 3), joints at rest."""
    return RobotState(
        stamp_ns=stamp_ns,
        frame_id="base",
        joint_positions_rad=(0.0,) * 6,
        joint_velocities_rad_s=(0.0,) * 6,
        camera_position_m=tuple(position),
        camera_quat_wxyz=tuple(matrix_to_quat_wxyz(rotation)),
        mode=mode,
    )


def circling_state(stamp_ns: int, t: float) -> RobotState:
    """The robot state ``t`` seconds into the circling camera motion of :func:`circling_camera_pose`."""
    return robot_state(stamp_ns, *circling_camera_pose(t))
