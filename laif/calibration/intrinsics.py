"""The camera's intrinsics and distortion from views of the board, and the check of a factory calibration.

:func:`calibrate` detects the board's corners in every view, keeps the views
with enough corners (not all on a line), and runs ``cv2.calibrateCamera``
(OpenCV's model: fx, fy, cx, cy and k1, k2, p1, p2, k3). It reports the RMS
reprojection error over all corners, each view's, the standard deviations
OpenCV estimates for each parameter, and how much of the image the corners
covered (a calibration is only good where there were corners: move the board
into the image's corners and tilt it).

:func:`check_factory` measures a given calibration (the ZED's or the
RealSense's factory values, or the settings' ``[intrinsics]``) against the
board: the board's pose in each view by PnP with those intrinsics, and the
reprojection error it leaves. A good calibration leaves about what the
corner detection itself errs (0.1-0.3 px); a wrong focal length or centre
leaves a pixel or more, growing towards the image's edges.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict

from laif.calibration.board import Board, Detection
from laif.calibration.camera import board_pose
from laif.calibration.errors import CalibrationError
from laif.calibration.images import Image
from laif.common.messages import CameraIntrinsics

#: Fewest corners of a view that is used (a view's pose has 6 unknowns; fewer corners tell little).
MIN_CORNERS = 8
#: Fewest usable views of a calibration.
MIN_VIEWS = 5
#: The image is cut into COVERAGE_CELLS x COVERAGE_CELLS cells for the coverage figure.
COVERAGE_CELLS = 4


class ViewReport(BaseModel):
    """One view: its name, the corners found, whether it was used (else why not) and its RMS error, px."""

    model_config = ConfigDict(frozen=True)

    name: str
    corners: int
    used: bool
    reason: str = ""
    rms_px: float | None = None
    max_px: float | None = None


class IntrinsicsResult(BaseModel):
    """A calibration: the parameters, OpenCV's standard deviation of each, and its errors and views."""

    model_config = ConfigDict(frozen=True)

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    distortion_k1_k2_p1_p2_k3: tuple[float, float, float, float, float]
    std_fx_fy_cx_cy_px: tuple[float, float, float, float]
    std_k1_k2_p1_p2_k3: tuple[float, float, float, float, float]
    rms_px: float
    views_used: int
    coverage: float
    views: list[ViewReport]

    def camera_intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(
            fx_px=self.fx_px,
            fy_px=self.fy_px,
            cx_px=self.cx_px,
            cy_px=self.cy_px,
            width_px=self.width_px,
            height_px=self.height_px,
            distortion_k1_k2_p1_p2_k3=self.distortion_k1_k2_p1_p2_k3,
        )


class FactoryCheck(BaseModel):
    """A given calibration measured against the board: RMS and largest reprojection error over every view."""

    model_config = ConfigDict(frozen=True)

    intrinsics: CameraIntrinsics
    rms_px: float
    max_px: float
    views_used: int
    views: list[ViewReport]


def detect_views(
    board: Board, images: Iterable[tuple[str, Image]]
) -> tuple[list[tuple[str, Detection]], list[ViewReport], tuple[int, int]]:
    """The usable detections, a report of every view, and the image size (all views must share it)."""
    usable: list[tuple[str, Detection]] = []
    reports: list[ViewReport] = []
    size: tuple[int, int] | None = None
    first = ""
    for name, image in images:
        height, width = image.shape[:2]
        if size is None:
            size, first = (width, height), name
        elif (width, height) != size:
            raise CalibrationError(
                f"image {name} is {width} x {height}, but {first} is {size[0]} x {size[1]}: "
                "calibrate one camera mode at a time"
            )
        detection = board.detect(image)
        if detection.count < MIN_CORNERS:
            reports.append(
                ViewReport(
                    name=name,
                    corners=detection.count,
                    used=False,
                    reason=f"fewer than {MIN_CORNERS} corners ({detection.markers} markers)",
                )
            )
        elif not board.usable(detection, MIN_CORNERS):
            reports.append(ViewReport(name=name, corners=detection.count, used=False, reason="corners on one line"))
        else:
            usable.append((name, detection))
            reports.append(ViewReport(name=name, corners=detection.count, used=True))
    if size is None:
        raise CalibrationError("no images")
    return usable, reports, size


def coverage(detections: Iterable[Detection], size: tuple[int, int], cells: int = COVERAGE_CELLS) -> float:
    """The fraction of the image's ``cells`` x ``cells`` cells that hold at least one detected corner."""
    hit = np.zeros((cells, cells), dtype=bool)
    for detection in detections:
        ix = np.clip((detection.pixels[:, 0] / size[0] * cells).astype(int), 0, cells - 1)
        iy = np.clip((detection.pixels[:, 1] / size[1] * cells).astype(int), 0, cells - 1)
        hit[iy, ix] = True
    return float(hit.mean())


def calibrate(
    board: Board, images: Iterable[tuple[str, Image]], fix_k3: bool = False, zero_tangential: bool = False
) -> IntrinsicsResult:
    """Intrinsics and distortion from ``images`` ((name, grey image) pairs) of ``board``."""
    usable, reports, size = detect_views(board, images)
    if len(usable) < MIN_VIEWS:
        raise CalibrationError(
            f"only {len(usable)} of {len(reports)} views show the board well enough "
            f"(at least {MIN_CORNERS} corners, not on one line); {MIN_VIEWS} are needed"
        )
    objects = [np.ascontiguousarray(d.points, dtype=np.float32).reshape(-1, 1, 3) for _, d in usable]
    pixels = [np.ascontiguousarray(d.pixels, dtype=np.float32).reshape(-1, 1, 2) for _, d in usable]
    flags = (cv2.CALIB_FIX_K3 if fix_k3 else 0) | (cv2.CALIB_ZERO_TANGENT_DIST if zero_tangential else 0)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, k, d, _rvecs, _tvecs, std_intrinsics, _std_extrinsics, per_view = cv2.calibrateCameraExtended(
            objects, pixels, size, None, None, flags=flags, criteria=criteria
        )
    except cv2.error as exc:
        raise CalibrationError(f"cv2.calibrateCamera failed: {str(exc).strip().splitlines()[-1]}") from None
    d = np.asarray(d, dtype=float).reshape(-1)[:5]
    std = np.asarray(std_intrinsics, dtype=float).reshape(-1)
    result_intrinsics = CameraIntrinsics(
        fx_px=float(k[0, 0]),
        fy_px=float(k[1, 1]),
        cx_px=float(k[0, 2]),
        cy_px=float(k[1, 2]),
        width_px=size[0],
        height_px=size[1],
        distortion_k1_k2_p1_p2_k3=tuple(float(v) for v in d),
    )
    errors = dict(zip((name for name, _ in usable), np.asarray(per_view, dtype=float).reshape(-1), strict=True))
    largest = {name: _max_error(detection, result_intrinsics) for name, detection in usable}
    views = [
        r.model_copy(update={"rms_px": float(errors[r.name]), "max_px": largest[r.name]}) if r.used else r
        for r in reports
    ]
    return IntrinsicsResult(
        fx_px=result_intrinsics.fx_px,
        fy_px=result_intrinsics.fy_px,
        cx_px=result_intrinsics.cx_px,
        cy_px=result_intrinsics.cy_px,
        width_px=size[0],
        height_px=size[1],
        distortion_k1_k2_p1_p2_k3=result_intrinsics.distortion_k1_k2_p1_p2_k3,
        std_fx_fy_cx_cy_px=tuple(float(v) for v in std[:4]),
        std_k1_k2_p1_p2_k3=tuple(float(v) for v in std[4:9]),
        rms_px=float(rms),
        views_used=len(usable),
        coverage=coverage((d for _, d in usable), size),
        views=views,
    )


def _max_error(detection: Detection, intrinsics: CameraIntrinsics) -> float:
    """The largest corner error of a view at the pose PnP finds with ``intrinsics`` (px)."""
    try:
        return board_pose(detection, intrinsics).max_px
    except (ValueError, cv2.error):
        return float("nan")


def check_factory(
    images: Iterable[tuple[str, Image]], intrinsics: CameraIntrinsics, board: Board | None = None
) -> FactoryCheck:
    """The reprojection error that ``intrinsics`` (a factory calibration) leaves on views of ``board``.

    The images must have the calibration's size (a ZED at HD720: 1280 x 720;
    ``scale_intrinsics`` of the perception settings is not applied here).
    """
    from laif.calibration.board import BoardSettings

    board = board or BoardSettings().board()
    usable, reports, size = detect_views(board, images)
    if size != (intrinsics.width_px, intrinsics.height_px):
        raise CalibrationError(
            f"the images are {size[0]} x {size[1]}, the calibration is for "
            f"{intrinsics.width_px} x {intrinsics.height_px}"
        )
    if not usable:
        raise CalibrationError(
            f"none of the {len(reports)} views shows the board well enough "
            f"(at least {MIN_CORNERS} corners, not on one line)"
        )
    squared: list[float] = []
    largest = 0.0
    measured: dict[str, tuple[float, float]] = {}
    for name, detection in usable:
        try:
            pose = board_pose(detection, intrinsics)
        except (ValueError, cv2.error):
            continue
        measured[name] = (pose.rms_px, pose.max_px)
        squared.append(pose.rms_px**2 * pose.corners)
        largest = max(largest, pose.max_px)
    counts = sum(d.count for name, d in usable if name in measured)
    views = [
        r.model_copy(update={"rms_px": measured[r.name][0], "max_px": measured[r.name][1]})
        if r.name in measured
        else r.model_copy(update={"used": False, "reason": r.reason or "no pose"})
        for r in reports
    ]
    if not measured:
        raise CalibrationError("no view gave a board pose with these intrinsics")
    return FactoryCheck(
        intrinsics=intrinsics,
        rms_px=float(np.sqrt(sum(squared) / counts)),
        max_px=largest,
        views_used=len(measured),
        views=views,
    )
