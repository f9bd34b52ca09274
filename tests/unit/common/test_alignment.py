"""The phase map between a repetition's ticks and the model's reference grid (laif.common.alignment)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from laif.common.alignment import (
    interpolate_ticks,
    model_at_phase,
    motion_over_age,
    phase_at_ticks,
    reaching_ticks,
    resting_point,
    to_reference,
)
from laif.common.human import VariedDemonstration
from laif.common.scene import TablePath

TICK_S = 0.002


def test_resampling_a_slow_warped_repetition_gives_the_reference_back() -> None:
    """A repetition at pace 0.7 with a warp, sampled on its own ticks, resampled on the reference grid,
    is the path at the reference times (to the linear interpolation's error)."""
    path = TablePath()
    demo = VariedDemonstration(
        path, pace=0.7, start_delay_s=0.4, warp_fraction=0.3, warp_coefficients=np.array([0.5, -0.3, 0.2])
    )
    t = np.arange(int(demo.duration_s / TICK_S) + 200) * TICK_S
    reference_ticks = int(round(path.duration_s / TICK_S)) + 1
    resampled = to_reference(demo.reference_time(t), demo.position(t), reference_ticks, TICK_S)
    truth = path.position(np.arange(reference_ticks) * TICK_S)
    assert np.abs(resampled - truth).max() < 1e-6


def test_a_pause_is_resampled_from_its_middle() -> None:
    phase = np.array([0.0, 0.1, 0.2, 0.2, 0.2, 0.2, 0.3])
    np.testing.assert_allclose(reaching_ticks(phase, np.array([0.05, 0.2, 0.25, -1.0, 9.0])), [0.5, 3.5, 5.5, 0.0, 6.0])
    with pytest.raises(ValueError, match="non-decreasing"):
        to_reference(np.array([0.0, 0.2, 0.1]), np.zeros(3), 4, 0.1)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), positions=st.lists(st.floats(-2.0, 12.0), min_size=1, max_size=20))
def test_interpolated_covariances_stay_positive_definite(seed: int, positions: list[float]) -> None:
    rng = np.random.default_rng(seed)
    factors = rng.normal(size=(10, 3, 3))
    covariances = factors @ factors.transpose(0, 2, 1) + 1e-9 * np.eye(3)
    between = interpolate_ticks(covariances, np.array(positions))
    assert np.linalg.eigvalsh(between).min() > 0.0
    np.testing.assert_allclose(between, between.transpose(0, 2, 1))


def test_the_phase_on_ticks_runs_on_at_the_last_rate() -> None:
    phase = phase_at_ticks(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.05, 0.1]), 251, TICK_S)
    assert phase[0] == 0.0  # held before the first observation
    assert phase[100] == pytest.approx(0.05)
    assert phase[250] == pytest.approx(0.1 + 0.5 * 0.2)
    np.testing.assert_array_equal(phase_at_ticks(np.zeros(0), np.zeros(0), 4, 0.5), [0.0, 0.5, 1.0, 1.5])


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), rank=st.sampled_from([2, 3]))
def test_the_resting_point_counts_the_model_once_and_every_frame(seed: int, n: int, rank: int) -> None:
    """It minimises (x - x1)^T Q^-1 (x - x1) + sum_k (x - p_k)^T L_k (x - p_k) (zero gradient, covariance the
    inverse Hessian), for frames with or without depth; it moves with the data; and n copies of a frame
    weigh as one frame of n times its information (the prior is not repeated)."""
    rng = np.random.default_rng(seed)
    goal = np.array([0.3, 0.1, 0.0])
    factor = rng.normal(size=(3, 3)) * 0.02
    Q = factor @ factor.T + 1e-6 * np.eye(3)
    x1 = goal + rng.normal(scale=0.01, size=3)
    points = goal + rng.normal(scale=0.01, size=(n, 3))
    bases = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0][:, :, :rank]
    information = np.einsum("nik,nk,njk->nij", bases, rng.uniform(1e2, 1e5, size=(n, rank)), bases)
    point, covariance = resting_point(x1, Q, points, information)
    hessian = np.linalg.inv(Q) + information.sum(axis=0)
    gradient = np.linalg.inv(Q) @ (point - x1) + np.einsum("nij,nj->i", information, point - points)
    assert np.abs(gradient).max() <= 1e-9 * np.abs(hessian).max() * 0.02
    np.testing.assert_allclose(covariance, np.linalg.inv(hessian), rtol=1e-8, atol=1e-14)
    shift = np.array([0.5, -0.2, 0.1])
    np.testing.assert_allclose(resting_point(x1 + shift, Q, points + shift, information)[0], point + shift, atol=1e-12)
    copies = resting_point(x1, Q, np.tile(points[:1], (n, 1)), np.tile(information[:1], (n, 1, 1)))
    once = resting_point(x1, Q, points[:1], n * information[:1])
    np.testing.assert_allclose(copies[0], once[0], atol=1e-12)
    np.testing.assert_allclose(copies[1], once[1], rtol=1e-9, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.floats(-20.0, 520.0), min_size=1, max_size=9))
def test_interpolation_on_ticks_is_numpys_linear_interpolation_held_at_the_ends(
    seed: int, positions: list[float]
) -> None:
    values = np.random.default_rng(seed).normal(size=(500, 3, 3))
    at = np.array(positions)
    got = interpolate_ticks(values, at)
    assert got.shape == (at.size, 3, 3)
    for i in range(3):
        for j in range(3):
            np.testing.assert_allclose(
                got[:, i, j], np.interp(at, np.arange(500), values[:, i, j]), rtol=1e-12, atol=1e-12
            )


def test_the_model_at_an_uncertain_phase_is_widened_along_its_velocity() -> None:
    tick_s, speed = 0.002, np.array([0.1, -0.05, 0.02])
    x1 = np.arange(501)[:, None] * tick_s * speed  # a straight line at constant velocity
    Q = np.broadcast_to(np.eye(3) * 1e-6, (501, 3, 3))
    prediction, covariance = model_at_phase(x1, Q, np.array([0.3, 0.5017, 2.0]), np.array([0.0, 0.02, 0.02]), tick_s)
    np.testing.assert_allclose(prediction, [0.3 * speed, 0.5017 * speed, 1.0 * speed], atol=1e-15)
    np.testing.assert_allclose(covariance[0], Q[0], atol=1e-18)
    np.testing.assert_allclose(covariance[1], Q[0] + 0.02**2 * np.outer(speed, speed), rtol=1e-9)


def test_the_motion_over_an_age_is_the_rate_times_the_path_velocity_held_at_the_start() -> None:
    tick_s, speed = 0.002, np.array([0.1, -0.05, 0.02])
    path = np.arange(501)[:, None] * tick_s * speed
    phase, rate = np.array([0.5, 0.01]), np.array([1.5, 1.0])
    age = np.array([[0.02, 0.1], [0.03, 0.0]])
    valid = np.array([[True, False], [True, True]])
    motion = motion_over_age(path, phase, rate, age, valid, tick_s)
    np.testing.assert_allclose(motion[0, 0], 1.5 * 0.02 * speed, rtol=1e-9)
    assert not motion[0, 1].any()  # no measurement there
    np.testing.assert_allclose(motion[1, 0], 0.01 * speed, rtol=1e-9)  # the earlier phase held at 0
    np.testing.assert_allclose(motion[1, 1], 0.0, atol=1e-18)
