"""A hand-eye calibration on the live cell: the camera of a perception settings file, and the robot moved
through the plan around the board by the operator client while the pairs are recorded."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from laif.calibration.board import BoardSettings
from laif.calibration.errors import CalibrationError
from laif.calibration.images import Image
from laif.calibration.pairs import board_from_view, record_pairs
from laif.calibration.plan import PlanSettings, plan
from laif.client.operator import OperatorClient
from laif.common.messages import CameraIntrinsics
from laif.common.service import load_settings
from laif.services.perception.settings import PerceptionSettings
from laif.services.perception.sources import FrameSource, SourceContext
from laif.services.robot_bridge.kinematics import UR5eKinematics


class LiveCamera:
    """A live source's newest frames; :meth:`capture` returns the first grey image taken after the call."""

    def __init__(self, source: FrameSource, name: Path) -> None:
        self._source = source
        self._stop = threading.Event()
        self._frames = source.frames(self._stop)
        self._name = name
        self.intrinsics: CameraIntrinsics | None = None

    def capture(self) -> Image:
        import cv2

        after = time.time_ns()
        for frame in self._frames:
            if frame.stamp_ns >= after and frame.bgr is not None:
                self.intrinsics = frame.intrinsics
                return cv2.cvtColor(frame.bgr, cv2.COLOR_BGR2GRAY)
        raise CalibrationError(f"the camera of {self._name} stopped delivering frames")

    def close(self) -> None:
        self._stop.set()
        self._source.disconnect()


def open_camera(perception: Path, cell: str) -> LiveCamera:
    """The camera of a perception settings file (its [source], its [intrinsics] if set), connected."""
    settings = load_settings(PerceptionSettings, "perception", perception)
    source = settings.source.create()
    if source.simulated:
        raise CalibrationError(
            f'the camera of {perception} is the simulated one ([source] type = "sim"), '
            "which has no images; use `laif calibrate render` for a dry run"
        )
    source.connect(
        SourceContext(
            camera=settings.camera,
            cell=cell,
            intrinsics=settings.intrinsics,
            scale_intrinsics=settings.scale_intrinsics,
        )
    )
    return LiveCamera(source, perception)


def record_live(
    client: OperatorClient,
    camera: LiveCamera,
    start: Sequence[float],
    kinematics: UR5eKinematics,
    board_settings: BoardSettings,
    plan_settings: Callable[[np.ndarray, np.ndarray], PlanSettings],
    record_dir: Path,
    speed_scale: float,
    settle_s: float,
    confirm: Callable[[str], bool],
    progress: Callable[[str], None],
) -> Path | None:
    """Move the robot to ``start``, find the board from there, move through the plan around it recording the
    pairs into ``record_dir``, and back to ``start``; the pairs file, or ``None`` if the operator said no.

    ``plan_settings`` gives the plan's settings for the board's centre and normal as seen from ``start``;
    ``confirm`` asks the operator before each motion, ``progress`` reports each step.
    """
    if not confirm("move the robot to the start configuration?"):
        return None
    client.move_to(start, speed_scale=speed_scale)
    image = camera.capture()
    state = client.latest_state()
    joints_now = state.joint_positions_rad if state is not None else start
    centre, normal = board_from_view(image, joints_now, board_settings.board(), camera.intrinsics, kinematics)
    planned = plan(plan_settings(centre, normal), joints_now, kinematics)
    for reason in planned.left_out:
        progress(f"  left out: {reason}")
    if len(planned.poses) < 3:
        raise CalibrationError(f"only {len(planned.poses)} of the planned poses are reachable")
    progress(f"the board is at {[round(float(v), 3) for v in centre]} (base frame); {len(planned.poses)} poses planned")
    if not confirm(f"move the robot through {len(planned.poses)} poses?"):
        return None

    def read_joints() -> Sequence[float]:
        latest = client.latest_state()
        if latest is None:
            raise CalibrationError("no robot state from the robot bridge")
        return latest.joint_positions_rad

    pairs_path = record_pairs(
        [pose.joints_rad for pose in planned.poses],
        lambda q: client.move_to(q, speed_scale=speed_scale),
        read_joints,
        camera.capture,
        record_dir,
        board_settings,
        camera.intrinsics,
        settle_s=settle_s,
        progress=progress,
    )
    progress("back to the start configuration")
    client.move_to(start, speed_scale=speed_scale)
    return pairs_path
