"""The recorded pairs of a hand-eye calibration (robot pose, image), their file, and recording them live.

A pairs file is JSON::

    {"version": 1,
     "board": {"squares_x": 7, "squares_y": 5, "square_m": 0.04, "marker_m": 0.03, "dictionary": "DICT_5X5_100"},
     "intrinsics": {"fx_px": ..., "fy_px": ..., "cx_px": ..., "cy_px": ..., "width_px": 1280, "height_px": 720,
                    "distortion_k1_k2_p1_p2_k3": [...]},
     "pairs": [{"image": "pose_00.png", "joints_rad": [q1, ..., q6]},
               {"image": "pose_01.png", "flange_translation_m": [x, y, z], "flange_quat_wxyz": [w, x, y, z]}]}

or CSV with a header: ``image,q1,q2,q3,q4,q5,q6`` or
``image,tx,ty,tz,qw,qx,qy,qz`` (``board`` and ``intrinsics`` then come from
the command line). Image paths are relative to the pairs file's folder.
``board`` and ``intrinsics`` are optional. Joints are preferred: the flange
pose is then computed by the robot bridge's own kinematics, the model the
calibrated transform is used with; a flange pose must be the DH flange in the
DH base frame (the controller's base frame, not ROS's ``base_link``), with
no TCP offset.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Self

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, model_validator

from laif.calibration import transforms as tf
from laif.calibration.board import Board, BoardSettings
from laif.calibration.camera import board_pose
from laif.calibration.errors import CalibrationError
from laif.calibration.hand_eye import Pair
from laif.calibration.images import Image, read_image, write_image
from laif.calibration.intrinsics import MIN_CORNERS, ViewReport
from laif.calibration.plan import flange_pose
from laif.common.messages import CameraIntrinsics, Joints6, QuatWxyz, Vec3
from laif.services.robot_bridge.kinematics import UR5eKinematics

PAIRS_VERSION = 1
JOINT_COLUMNS = ("q1", "q2", "q3", "q4", "q5", "q6")
POSE_COLUMNS = ("tx", "ty", "tz", "qw", "qx", "qy", "qz")


class PairRecord(BaseModel):
    """One recorded pair: the image file, and the joints or the flange pose (base from flange) it was taken at."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    image: str
    joints_rad: Joints6 | None = None
    flange_translation_m: Vec3 | None = None
    flange_quat_wxyz: QuatWxyz | None = None

    @model_validator(mode="after")
    def _one_pose(self) -> Self:
        pose = (self.flange_translation_m is not None, self.flange_quat_wxyz is not None)
        if pose[0] != pose[1]:
            raise ValueError("give both flange_translation_m and flange_quat_wxyz")
        if (self.joints_rad is not None) == pose[0]:
            raise ValueError("give either joints_rad or the flange pose (flange_translation_m, flange_quat_wxyz)")
        return self

    def base_from_flange(self, kinematics: UR5eKinematics) -> tf.Transform:
        if self.joints_rad is not None:
            return flange_pose(kinematics, self.joints_rad)
        assert self.flange_translation_m is not None and self.flange_quat_wxyz is not None
        return tf.from_quat(self.flange_translation_m, self.flange_quat_wxyz)


class PairsFile(BaseModel):
    """A pairs file: the board and the camera's intrinsics (optional) and the pairs."""

    model_config = ConfigDict(extra="forbid")

    version: int = PAIRS_VERSION
    board: BoardSettings | None = None
    intrinsics: CameraIntrinsics | None = None
    pairs: list[PairRecord] = []


def _validation_message(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(part) for part in first["loc"]) or "the file"
    more = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return f"{where}: {first['msg']}{more}"


def load_pairs(path: Path) -> PairsFile:
    """A pairs file (JSON, or CSV by its suffix), or a :class:`CalibrationError` naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"pairs file {path} does not exist") from None
    except IsADirectoryError:
        raise CalibrationError(f"pairs file {path} is a folder") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"pairs file {path} is not UTF-8 text") from None
    except OSError as exc:
        raise CalibrationError(f"pairs file {path} cannot be read: {exc.strerror or exc}") from None
    if path.suffix.lower() == ".csv":
        return _load_csv(path, text)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationError(
            f"pairs file {path} is not valid JSON: line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    try:
        pairs = PairsFile.model_validate(data)
    except ValidationError as exc:
        raise CalibrationError(f"pairs file {path}: {_validation_message(exc)}") from None
    if pairs.version != PAIRS_VERSION:
        raise CalibrationError(f"pairs file {path} has version {pairs.version}; this laif reads {PAIRS_VERSION}")
    return pairs


def _load_csv(path: Path, text: str) -> PairsFile:
    rows = list(csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#")))
    if not rows:
        raise CalibrationError(f"pairs file {path} is empty")
    header = [cell.strip() for cell in rows[0]]
    if header == ["image", *JOINT_COLUMNS]:
        joints = True
    elif header == ["image", *POSE_COLUMNS]:
        joints = False
    else:
        raise CalibrationError(
            f"pairs file {path}: the header must be image,{','.join(JOINT_COLUMNS)} or "
            f"image,{','.join(POSE_COLUMNS)}, not {','.join(header)}"
        )
    records = []
    for number, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise CalibrationError(f"pairs file {path} line {number}: {len(row)} values, {len(header)} expected")
        try:
            values = [float(cell) for cell in row[1:]]
            record = (
                PairRecord(image=row[0].strip(), joints_rad=tuple(values))
                if joints
                else PairRecord(
                    image=row[0].strip(), flange_translation_m=tuple(values[:3]), flange_quat_wxyz=tuple(values[3:])
                )
            )
        except ValueError as exc:
            message = _validation_message(exc) if isinstance(exc, ValidationError) else str(exc)
            raise CalibrationError(f"pairs file {path} line {number}: {message}") from None
        records.append(record)
    return PairsFile(pairs=records)


def save_pairs(path: Path, pairs: PairsFile) -> None:
    """Write a pairs file (JSON), replacing it atomically so a crash leaves the previous complete file."""
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(pairs.model_dump_json(indent=2, exclude_none=True) + "\n", encoding="utf-8")
    temporary.replace(path)


def build_pairs(
    pairs: PairsFile, folder: Path, board: Board, intrinsics: CameraIntrinsics, kinematics: UR5eKinematics | None = None
) -> tuple[list[Pair], list[ViewReport]]:
    """Detect the board in each pair's image and find its pose; the usable pairs and a report of each."""
    kinematics = kinematics or UR5eKinematics()
    usable: list[Pair] = []
    reports: list[ViewReport] = []
    for record in pairs.pairs:
        path = folder / record.image
        image = read_image(path)
        if image.shape[:2] != (intrinsics.height_px, intrinsics.width_px):
            raise CalibrationError(
                f"image {path} is {image.shape[1]} x {image.shape[0]}; the intrinsics are for "
                f"{intrinsics.width_px} x {intrinsics.height_px}"
            )
        detection = board.detect(image)
        if not board.usable(detection, MIN_CORNERS):
            reports.append(
                ViewReport(
                    name=record.image,
                    corners=detection.count,
                    used=False,
                    reason=f"fewer than {MIN_CORNERS} corners, or on one line",
                )
            )
            continue
        pose = board_pose(detection, intrinsics)
        usable.append(Pair(record.image, record.base_from_flange(kinematics), pose.camera_from_board, detection))
        reports.append(
            ViewReport(name=record.image, corners=detection.count, used=True, rms_px=pose.rms_px, max_px=pose.max_px)
        )
    return usable, reports


def board_from_view(
    image: Image, joints: Sequence[float], board: Board, intrinsics: CameraIntrinsics, kinematics: UR5eKinematics
) -> tuple[np.ndarray, np.ndarray]:
    """The board's centre and its camera-side normal in the base frame, seen from ``joints`` (nominal hand-eye).

    This is where the plan puts the cap; a live calibration starts with it.
    """
    detection = board.detect(image)
    if not board.usable(detection, MIN_CORNERS):
        raise CalibrationError(
            f"the camera does not see the board from the start pose ({detection.count} corners, "
            f"{detection.markers} markers): put the board in view"
        )
    camera_from_board = board_pose(detection, intrinsics).camera_from_board
    position, rotation = kinematics.camera_pose(np.asarray(joints, dtype=float))
    base_from_board = tf.make(rotation, position) @ camera_from_board
    centre = base_from_board[:3, :3] @ board.settings.centre_m + base_from_board[:3, 3]
    return centre, -base_from_board[:3, 2]  # the board's z points into it: its camera side is -z


def record_pairs(
    joints_plan: Sequence[Sequence[float]],
    move: Callable[[Sequence[float]], None],
    read_joints: Callable[[], Sequence[float]],
    capture: Callable[[], Image],
    out_dir: Path,
    board: BoardSettings,
    intrinsics: CameraIntrinsics,
    settle_s: float = 0.5,
    progress: Callable[[str], None] = lambda line: None,
) -> Path:
    """Move through ``joints_plan``, take an image at each pose, and write the images and ``pairs.json``.

    ``move`` returns when the robot is at rest at the joints; the joints
    recorded are those ``read_joints`` reports after ``settle_s`` (what the
    robot reached, not what was asked), and the image is the first that
    ``capture`` returns after that. The pairs file is rewritten after every
    pose, so an interrupted run keeps what it recorded.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "pairs.json"
    pairs = PairsFile(board=board, intrinsics=intrinsics)
    for index, joints in enumerate(joints_plan):
        move(joints)
        time.sleep(settle_s)
        reached = tuple(float(q) for q in read_joints())
        image = capture()
        name = f"pose_{index:02d}.png"
        write_image(out_dir / name, image)
        pairs.pairs.append(PairRecord(image=name, joints_rad=reached))
        save_pairs(path, pairs)
        progress(f"pose {index + 1}/{len(joints_plan)}: {name} at q = {np.round(reached, 4).tolist()}")
    return path
