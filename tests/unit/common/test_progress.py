"""The enough-repetitions cue (laif.common.progress): camera motion and the improvement criterion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from laif.common.geometry import matrix_to_quat_wxyz, so3_exp
from laif.common.messages import RepetitionStats
from laif.common.progress import CameraMotion, camera_rotation_rad, repetition_progress


def stats(mean_det_P: float) -> RepetitionStats:
    return RepetitionStats(ticks=10, measured_ticks=10, duration_s=1.0, mean_det_P=mean_det_P, max_det_P=mean_det_P)


@given(st.floats(0.0, 3.0), st.integers(2, 50))
def test_the_rotation_about_one_axis_in_steps_adds_up_to_its_angle(angle: float, steps: int) -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rotations = np.array([so3_exp(axis * angle * k / steps) for k in range(steps + 1)])
    assert camera_rotation_rad(rotations) == pytest.approx(angle, abs=1e-9)


def test_camera_motion_measures_a_circle_and_ignores_states_outside_the_repetition() -> None:
    motion = CameraMotion(start_ns=1_000)
    motion.stop_ns = 1_000 + 100 * 1_000
    radius, turn = 0.5, 1.0  # a camera on a circle, always facing its centre: it turns as much as it goes round
    for k in range(-20, 140):
        angle = turn * k / 100
        rotation = so3_exp(np.array([0.0, 0.0, angle]))
        motion.add(
            1_000 + k * 1_000, radius * np.array([math.cos(angle), math.sin(angle), 0.0]), matrix_to_quat_wxyz(rotation)
        )
    motion.add(1_000 + 50 * 1_000, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))  # out of order: ignored
    chord = 2 * radius * math.sin(turn / 100 / 2)
    assert motion.travel_m == pytest.approx(100 * chord, rel=1e-9)
    assert motion.rotation_rad == pytest.approx(turn, rel=1e-9)


@pytest.mark.parametrize("repetition", [2, 3, 4, 5])
def test_equally_good_repetitions_say_enough_once_the_size_shrinks_by_less_than_the_threshold(repetition: int) -> None:
    # With equally informative views P_i ~ P_1 / i, so det P_i / det P_(i-1) = ((i - 1) / i)^3 and the size
    # (det P)^(1/6) falls by 1 - sqrt((i - 1) / i): 29 %, 18 %, 13 %, 11 % at repetitions 2 to 5.
    previous, current = stats(1e-6 / (repetition - 1) ** 3), stats(1e-6 / repetition**3)
    cue = repetition_progress(previous, current, CameraMotion(0), threshold=0.25)
    assert cue.det_P_improvement == pytest.approx(1 - ((repetition - 1) / repetition) ** 3)
    assert cue.size_improvement == pytest.approx(1 - math.sqrt((repetition - 1) / repetition))
    assert cue.enough == (repetition >= 3)


def test_the_first_repetition_has_nothing_to_compare_and_is_never_enough() -> None:
    cue = repetition_progress(None, stats(1e-3), CameraMotion(0), threshold=0.25)
    assert cue.det_P_improvement is None and cue.size_improvement is None and not cue.enough
