"""Whether another repetition is worth it: the paper's "enough repetitions" cue as a measured criterion.

With the person's spread estimated (the default): enough once the skill's uncertainty has fallen below the
person's own spread (:func:`repetition_progress`). Without it, as follows.

The paper (section IV) stops after three repetitions because by then "the
velocity (i.e. its total motion) of the sensor ... was significantly reduced,
as the volume of iP was relatively small". Both are measured here after each
repetition: how much the uncertainty shrank from the previous repetition,
and how far the camera moved.

``det P`` is the squared volume of the 1-sigma ellipsoid up to a constant, so
it falls fast (about ``((i - 1) / i)^3`` per repetition for equally good
views) and its relative improvement is always large. The criterion uses the
ellipsoid's size instead, ``(det P)^(1/6)`` (the geometric mean of its
semi-axes, in metres): another repetition adds little once the size fell by
less than ``threshold`` from the previous repetition.
"""

from __future__ import annotations

import math

import numpy as np

from laif.common.geometry import FloatArray, quat_wxyz_to_matrix, so3_log
from laif.common.messages import RepetitionProgress, RepetitionStats


def rotation_angle_rad(previous: FloatArray, current: FloatArray) -> FloatArray:
    """The angle of each rotation from ``previous`` (n, 3, 3) to ``current`` (n, 3, 3) -> (n,)."""
    relative = current @ np.swapaxes(previous, -1, -2)
    return np.array([np.linalg.norm(so3_log(r)) for r in relative]).reshape(-1)


def camera_rotation_rad(rotations: FloatArray) -> float:
    """Total rotation angle along a sequence of camera orientations (n, 3, 3)."""
    if rotations.shape[0] < 2:
        return 0.0
    return float(rotation_angle_rad(rotations[:-1], rotations[1:]).sum())


class CameraMotion:
    """The camera's path length and total rotation over the robot states of one repetition.

    Parameters
    ----------
    start_ns : the repetition's start; earlier states are ignored.
    """

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self.stop_ns: int | None = None
        self.travel_m = 0.0
        self.rotation_rad = 0.0
        self._last: tuple[int, FloatArray, FloatArray] | None = None

    def add(self, stamp_ns: int, position_m: FloatArray, quat_wxyz: FloatArray) -> None:
        """A robot state's camera pose: (3,) position and (4,) unit quaternion; out-of-order and out-of-range
        states are ignored."""
        if stamp_ns < self.start_ns or (self.stop_ns is not None and stamp_ns > self.stop_ns):
            return
        if self._last is not None and stamp_ns <= self._last[0]:
            return
        position, rotation = (
            np.asarray(position_m, dtype=float),
            quat_wxyz_to_matrix(np.asarray(quat_wxyz, dtype=float)),
        )
        if self._last is not None:
            self.travel_m += float(np.linalg.norm(position - self._last[1]))
            self.rotation_rad += float(rotation_angle_rad(self._last[2][None], rotation[None])[0])
        self._last = (stamp_ns, position, rotation)


def repetition_progress(
    previous: RepetitionStats | None,
    current: RepetitionStats,
    motion: CameraMotion,
    threshold: float,
    skill_to_spread: float = 1.0,
) -> RepetitionProgress:
    """The cue after a repetition, from its statistics and the previous repetition's (None for the first).

    With the person's spread estimated, another repetition adds little once the skill is known better than the
    person repeats it: its uncertainty (``skill_uncertainty_m``) below ``skill_to_spread`` times their spread
    (``person_spread_m``); a repetition more then teaches the skill less than the person's own variation
    blurs it. Without the spread (the paper's person, who never varies), the size rule of the module docstring.

    Parameters
    ----------
    previous, current : the two repetitions' statistics.
    motion : the camera's motion during the current repetition.
    threshold : the smallest size improvement (fraction) worth another repetition.
    skill_to_spread : the ratio of the skill's uncertainty to the person's spread below which it is enough.
    """
    det_improvement = size_improvement = None
    if previous is not None and previous.mean_det_P > 0.0:
        ratio = current.mean_det_P / previous.mean_det_P
        det_improvement = 1.0 - ratio
        size_improvement = 1.0 - math.pow(ratio, 1.0 / 6.0)
    spread, skill = current.person_spread_m, current.skill_uncertainty_m
    if spread is not None and skill is not None and previous is not None:
        enough = skill < skill_to_spread * spread
    else:
        enough = size_improvement is not None and size_improvement < threshold
    return RepetitionProgress(
        det_P_improvement=det_improvement,
        size_improvement=size_improvement,
        camera_travel_m=motion.travel_m,
        camera_rotation_rad=motion.rotation_rad,
        threshold=threshold,
        skill_uncertainty_m=skill,
        person_spread_m=spread,
        enough=enough,
    )
