"""The eye-in-hand transform X (flange from camera) from pairs of flange poses and board poses: AX = XB.

For pairs i, j the flange moved by ``A = F_i^-1 F_j`` (F = base from flange,
from the robot's joints) while the board, fixed in the base frame, moved in
the camera by ``B = C_i C_j^-1`` (C = camera from board, from PnP), and
``A X = X B``. ``cv2.calibrateHandEye`` solves it by each method (Tsai-Lenz,
Park-Martin, Horaud, Andreff, Daniilidis); the methods fail differently on bad
data, so their *spread* (the largest distance and angle between any two) is
the first check of a calibration: a few tenths of a millimetre and hundredths
of a degree on good data, centimetres when the poses turn too little or about
one axis only.

Residuals of a solution X: with it, every view predicts the board's pose in
the base frame, ``F_i X C_i``; the board did not move, so the predictions'
scatter about their mean (translation mm, rotation deg, per view and RMS) is
what X leaves unexplained, together with the reprojection error of the board
corners from the mean board pose through ``(F_i X)^-1`` (px).

The result written to ``[hand_eye]`` is the ``refined`` solution: the
closed-form solution with the smallest reprojection error, refined by least
squares over X and the board pose on the reprojection error of every corner
of every view (what the camera actually measured), unless ``method`` names one
of the closed-form methods.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict
from scipy.optimize import least_squares

from laif.calibration import transforms as tf
from laif.calibration.board import Detection
from laif.calibration.camera import camera_matrix, distortion, reprojection_errors
from laif.calibration.errors import CalibrationError
from laif.calibration.transforms import Transform
from laif.common.messages import CameraIntrinsics

#: OpenCV's hand-eye methods, by the name the command line and the report use.
METHODS: dict[str, int] = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
REFINED = "refined"
#: Fewest pairs of a calibration (two motions about non-parallel axes need three poses; use 10 or more).
MIN_PAIRS = 3
#: The flange's orientations must spread by at least this much (deg) for the rotation to be observable.
MIN_ROTATION_SPREAD_DEG = 5.0


@dataclass(frozen=True)
class Pair:
    """One view: base from flange (the robot's), camera from board (PnP), and the detection it came from."""

    name: str
    base_from_flange: Transform
    camera_from_board: Transform
    detection: Detection | None = None


class ViewResidual(BaseModel):
    """How far one view's prediction of the board pose is from the mean: mm, deg, and its reprojection px."""

    model_config = ConfigDict(frozen=True)

    name: str
    translation_mm: float
    rotation_deg: float
    reprojection_rms_px: float | None = None


class MethodResult(BaseModel):
    """One method's X (flange from camera) and its residuals; ``error`` says why a method gave none."""

    model_config = ConfigDict(frozen=True)

    method: str
    translation_m: tuple[float, float, float] | None = None
    quat_wxyz: tuple[float, float, float, float] | None = None
    residual_translation_mm: float | None = None
    residual_rotation_deg: float | None = None
    reprojection_rms_px: float | None = None
    error: str = ""

    def transform(self) -> Transform:
        assert self.translation_m is not None and self.quat_wxyz is not None
        return tf.from_quat(self.translation_m, self.quat_wxyz)


class HandEyeResult(BaseModel):
    """The chosen X, every method's, their spread, the residuals of the chosen one per view, the board pose."""

    model_config = ConfigDict(frozen=True)

    method: str
    translation_m: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    residual_translation_mm: float
    residual_rotation_deg: float
    reprojection_rms_px: float | None
    spread_translation_mm: float
    spread_rotation_deg: float
    pairs_used: int
    rotation_spread_deg: float
    board_translation_m: tuple[float, float, float]
    board_quat_wxyz: tuple[float, float, float, float]
    methods: list[MethodResult]
    views: list[ViewResidual]

    def transform(self) -> Transform:
        return tf.from_quat(self.translation_m, self.quat_wxyz)


def _residuals(
    pairs: Sequence[Pair], x: Transform, intrinsics: CameraIntrinsics | None
) -> tuple[Transform, list[ViewResidual], float, float, float | None]:
    """The mean board pose X predicts, each view's deviation, and the RMS translation, rotation and px."""
    boards = [p.base_from_flange @ x @ p.camera_from_board for p in pairs]
    board = tf.mean(boards)
    views: list[ViewResidual] = []
    squared_px: list[float] = []
    corners = 0
    for pair, predicted in zip(pairs, boards, strict=True):
        distance, angle = tf.difference(predicted, board)
        px = None
        if pair.detection is not None and intrinsics is not None:
            camera_from_board = tf.invert(pair.base_from_flange @ x) @ board
            errors = reprojection_errors(pair.detection, camera_from_board, intrinsics)
            squared_px.append(float(np.sum(errors**2)))
            corners += errors.size
            px = float(np.sqrt(np.mean(errors**2)))
        views.append(
            ViewResidual(name=pair.name, translation_mm=distance * 1e3, rotation_deg=angle, reprojection_rms_px=px)
        )
    rms_mm = float(np.sqrt(np.mean([v.translation_mm**2 for v in views])))
    rms_deg = float(np.sqrt(np.mean([v.rotation_deg**2 for v in views])))
    rms_px = float(np.sqrt(sum(squared_px) / corners)) if corners else None
    return board, views, rms_mm, rms_deg, rms_px


def _method_result(name: str, pairs: Sequence[Pair], x: Transform, intrinsics: CameraIntrinsics | None) -> MethodResult:
    _board, _views, rms_mm, rms_deg, rms_px = _residuals(pairs, x, intrinsics)
    translation, quat = tf.to_quat(x)
    return MethodResult(
        method=name,
        translation_m=tuple(translation),
        quat_wxyz=tuple(quat),
        residual_translation_mm=rms_mm,
        residual_rotation_deg=rms_deg,
        reprojection_rms_px=rms_px,
    )


def _opencv_message(exc: Exception) -> str:
    """The reason of an OpenCV error without its source location ("error: (-7:...) REASON in function ...")."""
    text = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
    match = re.search(r"error: \(-?\d+:[^)]*\) (.*?)(?: in function .*)?$", text)
    return match.group(1) if match else text


def rotation_spread_deg(pairs: Sequence[Pair]) -> float:
    """The largest angle between any two flange orientations of ``pairs``."""
    rotations = [p.base_from_flange[:3, :3] for p in pairs]
    return max(
        (tf.rotation_angle_deg(a.T @ b) for i, a in enumerate(rotations) for b in rotations[i + 1 :]), default=0.0
    )


def closed_form(pairs: Sequence[Pair], method: str) -> Transform:
    """X by one of OpenCV's methods (:data:`METHODS`)."""
    rotations_flange = [p.base_from_flange[:3, :3] for p in pairs]
    translations_flange = [p.base_from_flange[:3, 3].reshape(3, 1) for p in pairs]
    rotations_board = [p.camera_from_board[:3, :3] for p in pairs]
    translations_board = [p.camera_from_board[:3, 3].reshape(3, 1) for p in pairs]
    rotation, translation = cv2.calibrateHandEye(
        rotations_flange, translations_flange, rotations_board, translations_board, method=METHODS[method]
    )
    x = tf.make(rotation, translation.reshape(3))
    if not np.all(np.isfinite(x)) or abs(np.linalg.det(x[:3, :3]) - 1.0) > 1e-6:
        raise ValueError("no finite rotation")
    return x


def refine(pairs: Sequence[Pair], x: Transform, intrinsics: CameraIntrinsics) -> Transform:
    """X refined by least squares on the reprojection error of every corner (X and the board pose free)."""
    board = tf.mean([p.base_from_flange @ x @ p.camera_from_board for p in pairs])
    used = [p for p in pairs if p.detection is not None]
    k, d = camera_matrix(intrinsics), distortion(intrinsics)

    def unpack(params: NDArray[np.float64]) -> tuple[Transform, Transform]:
        return tf.make(params[0:3], params[3:6]) @ x, tf.make(params[6:9], params[9:12]) @ board

    def residuals(params: NDArray[np.float64]) -> NDArray[np.float64]:
        x_now, board_now = unpack(params)
        out = []
        for pair in used:
            assert pair.detection is not None
            camera_from_board = tf.invert(pair.base_from_flange @ x_now) @ board_now
            rvec = cv2.Rodrigues(camera_from_board[:3, :3])[0]
            projected, _ = cv2.projectPoints(pair.detection.points, rvec, camera_from_board[:3, 3], k, d)
            out.append((projected.reshape(-1, 2) - pair.detection.pixels).reshape(-1))
        return np.concatenate(out)

    # Corrections left-multiplied (x = dX x0, board = dB board0): small rotation vectors and translations.
    solution = least_squares(residuals, np.zeros(12), method="lm", x_scale="jac")
    refined, _board = unpack(solution.x)
    return refined


def solve(
    pairs: Sequence[Pair],
    intrinsics: CameraIntrinsics | None = None,
    methods: Sequence[str] = tuple(METHODS),
    method: str = REFINED,
) -> HandEyeResult:
    """X by every method in ``methods``, their spread, and the chosen ``method``'s residuals.

    ``method`` is ``"refined"`` (the default: the best closed-form solution
    refined on the reprojection error; needs ``intrinsics`` and the pairs'
    detections) or one of ``methods``.
    """
    if len(pairs) < MIN_PAIRS:
        raise CalibrationError(
            f"only {len(pairs)} pairs show the board; at least {MIN_PAIRS} are needed "
            "(10 or more spread over the cap are recommended)"
        )
    spread_rot = rotation_spread_deg(pairs)
    if spread_rot < MIN_ROTATION_SPREAD_DEG:
        raise CalibrationError(
            f"the flange turned by only {spread_rot:.1f} deg over the pairs; the rotation of X "
            f"cannot be found (turn it by more than {MIN_ROTATION_SPREAD_DEG:g} deg, about "
            "several axes)"
        )
    results: list[MethodResult] = []
    solutions: dict[str, Transform] = {}
    for name in methods:
        try:
            x = closed_form(pairs, name)
        except (cv2.error, ValueError) as exc:
            results.append(MethodResult(method=name, error=_opencv_message(exc)))
            continue
        solutions[name] = x
        results.append(_method_result(name, pairs, x, intrinsics))
    if not solutions:
        raise CalibrationError(
            "no hand-eye method found a solution: " + "; ".join(f"{r.method}: {r.error}" for r in results)
        )
    found = [r for r in results if not r.error]
    spread_mm = max(
        (
            tf.difference(solutions[a.method], solutions[b.method])[0] * 1e3
            for i, a in enumerate(found)
            for b in found[i + 1 :]
        ),
        default=0.0,
    )
    spread_deg = max(
        (
            tf.difference(solutions[a.method], solutions[b.method])[1]
            for i, a in enumerate(found)
            for b in found[i + 1 :]
        ),
        default=0.0,
    )

    def score(result: MethodResult) -> float:
        value = result.reprojection_rms_px if result.reprojection_rms_px is not None else result.residual_translation_mm
        return float("inf") if value is None else value

    best = min(found, key=score)
    if method == REFINED:
        if intrinsics is None or not any(p.detection is not None for p in pairs):
            raise CalibrationError(
                "the refined solution needs the camera's intrinsics and the detected corners; "
                f"choose one of {', '.join(METHODS)}"
            )
        chosen = refine(pairs, solutions[best.method], intrinsics)
        results.append(_method_result(REFINED, pairs, chosen, intrinsics))
    elif method in solutions:
        chosen = solutions[method]
    else:
        why = next((r.error for r in results if r.method == method), "not computed")
        raise CalibrationError(f"hand-eye method {method!r} gave no solution: {why}")
    board, views, rms_mm, rms_deg, rms_px = _residuals(pairs, chosen, intrinsics)
    translation, quat = tf.to_quat(chosen)
    board_translation, board_quat = tf.to_quat(board)
    return HandEyeResult(
        method=method,
        translation_m=tuple(translation),
        quat_wxyz=tuple(quat),
        residual_translation_mm=rms_mm,
        residual_rotation_deg=rms_deg,
        reprojection_rms_px=rms_px,
        spread_translation_mm=spread_mm,
        spread_rotation_deg=spread_deg,
        pairs_used=len(pairs),
        rotation_spread_deg=spread_rot,
        board_translation_m=tuple(board_translation),
        board_quat_wxyz=tuple(board_quat),
        methods=results,
        views=views,
    )
