"""The hand-eye of a recorded pairs file: its images' board poses and its robot poses (through the bridge's
kinematics) solved by every method, the report of ``laif calibrate hand-eye`` and the ``[hand_eye]`` section it
writes."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

from laif.calibration.board import Board
from laif.calibration.errors import CalibrationError
from laif.calibration.hand_eye import HandEyeResult, solve
from laif.calibration.intrinsics import ViewReport
from laif.calibration.pairs import PairsFile, build_pairs
from laif.common.messages import CameraIntrinsics
from laif.services.robot_bridge.kinematics import UR5eKinematics


class PairsSolution(NamedTuple):
    """The hand-eye of a pairs file and the report of each of its views."""

    views: list[ViewReport]
    result: HandEyeResult

    def report(self, pairs_path: Path, recorded: PairsFile) -> dict[str, Any]:
        """The JSON report: the pairs file, its views and the result."""
        return {
            "pairs_file": str(pairs_path),
            "pairs": len(recorded.pairs),
            "images": [v.model_dump(mode="json") for v in self.views],
            **self.result.model_dump(mode="json"),
        }

    def hand_eye_section(self, pairs_path: Path, stamp: str) -> tuple[dict[str, Any], list[str]]:
        """The ``[hand_eye]`` values to write (rounded to what the bridge can tell apart) and the comment lines
        that say where they came from."""
        result = self.result
        values = {
            "translation_m": [round(v, 6) for v in result.translation_m],
            "quat_wxyz": [round(v, 8) for v in result.quat_wxyz],
        }
        comments = [
            "Flange-from-camera transform (eye-in-hand).",
            f"laif calibrate hand-eye, {stamp}: {result.pairs_used} pairs of {pairs_path}, {result.method}; "
            f"residuals {result.residual_translation_mm:.2f} mm, {result.residual_rotation_deg:.3f} deg"
            + (f", {result.reprojection_rms_px:.2f} px" if result.reprojection_rms_px is not None else "")
            + f"; methods' spread {result.spread_translation_mm:.2f} mm, {result.spread_rotation_deg:.3f} deg",
        ]
        return values, comments


def solve_pairs(
    recorded: PairsFile,
    pairs_path: Path,
    board: Board,
    intrinsics: CameraIntrinsics | None,
    kinematics: UR5eKinematics,
    method: str,
) -> PairsSolution:
    """Solve the pairs of ``recorded`` (read from ``pairs_path``, whose folder holds the images) with ``method``.

    ``intrinsics`` default to the pairs file's; without either, or without pairs, a :class:`CalibrationError`.
    """
    if intrinsics is None:
        intrinsics = recorded.intrinsics
    if intrinsics is None:
        raise CalibrationError(
            f"pairs file {pairs_path} has no intrinsics: give --intrinsics "
            "(zed2-hd720, a perception settings TOML or a laif calibrate intrinsics --json file)"
        )
    if not recorded.pairs:
        raise CalibrationError(f"pairs file {pairs_path} has no pairs")
    pairs, views = build_pairs(recorded, pairs_path.parent, board, intrinsics, kinematics)
    return PairsSolution(views, solve(pairs, intrinsics, method=method))
