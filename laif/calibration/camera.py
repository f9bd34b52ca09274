"""The camera model of a calibration (K and the distortion vector) and the board's pose seen by it."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from laif.calibration.board import Detection
from laif.calibration.transforms import Transform, make
from laif.common.messages import CameraIntrinsics


def camera_matrix(intrinsics: CameraIntrinsics) -> NDArray[np.float64]:
    """The 3 x 3 camera matrix K."""
    return np.array(
        [[intrinsics.fx_px, 0.0, intrinsics.cx_px], [0.0, intrinsics.fy_px, intrinsics.cy_px], [0.0, 0.0, 1.0]]
    )


def distortion(intrinsics: CameraIntrinsics) -> NDArray[np.float64]:
    """OpenCV's distortion vector (k1, k2, p1, p2, k3)."""
    return np.array(intrinsics.distortion_k1_k2_p1_p2_k3, dtype=np.float64)


@dataclass(frozen=True)
class BoardPose:
    """The board's pose in one view (T_camera_board) and how well it reprojects: RMS and largest error, px."""

    camera_from_board: Transform
    rms_px: float
    max_px: float
    corners: int


def reprojection_errors(
    detection: Detection, camera_from_board: Transform, intrinsics: CameraIntrinsics
) -> NDArray[np.float64]:
    """Distance (px) between each detected corner and the corner projected at ``camera_from_board``, (N,)."""
    rvec = cv2.Rodrigues(camera_from_board[:3, :3])[0]
    projected, _ = cv2.projectPoints(
        detection.points, rvec, camera_from_board[:3, 3], camera_matrix(intrinsics), distortion(intrinsics)
    )
    return np.linalg.norm(projected.reshape(-1, 2) - detection.pixels, axis=1)


def board_pose(detection: Detection, intrinsics: CameraIntrinsics) -> BoardPose:
    """The board's pose from its detected corners: IPPE (planar PnP), refined by Levenberg-Marquardt."""
    k, d = camera_matrix(intrinsics), distortion(intrinsics)
    points = np.ascontiguousarray(detection.points, dtype=np.float64)
    pixels = np.ascontiguousarray(detection.pixels, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(points, pixels, k, d, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("solvePnP found no pose")
    rvec, tvec = cv2.solvePnPRefineLM(points, pixels, k, d, rvec, tvec)
    transform = make(rvec.reshape(3), tvec.reshape(3))
    errors = reprojection_errors(detection, transform, intrinsics)
    return BoardPose(transform, float(np.sqrt(np.mean(errors**2))), float(errors.max()), detection.count)


#: Names of known factory calibrations that ``--intrinsics``/``--check`` accept besides a file.
KNOWN_INTRINSICS = ("zed2-hd720",)


def load_intrinsics(source: str) -> CameraIntrinsics:
    """Intrinsics from ``source``: ``zed2-hd720`` (SPEC's ZED 2 factory values), a perception settings TOML (its
    ``[intrinsics]``) or a JSON file (``laif calibrate intrinsics --json`` output, or the fields themselves)."""
    import json
    from pathlib import Path

    from pydantic import ValidationError

    from laif.calibration.errors import CalibrationError
    from laif.common.errors import SettingsError
    from laif.common.reference import ZED2_HD720
    from laif.common.settings_loading import read_settings_file

    if source == "zed2-hd720":
        return ZED2_HD720
    path = Path(source)
    if path.suffix.lower() == ".toml":
        try:
            data = read_settings_file(path).get("intrinsics")
        except SettingsError as exc:
            raise CalibrationError(str(exc)) from None
        if data is None:
            raise CalibrationError(f"settings file {path} has no [intrinsics] section")
    else:
        try:
            loaded = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CalibrationError(
                f"intrinsics file {path} does not exist (or give one of {', '.join(KNOWN_INTRINSICS)})"
            ) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"intrinsics file {path} cannot be read as JSON: {exc}") from None
        data = loaded.get("intrinsics", loaded) if isinstance(loaded, dict) else loaded
    try:
        return CameraIntrinsics.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "the intrinsics"
        raise CalibrationError(f"intrinsics in {path}: {where}: {first['msg']}") from None
