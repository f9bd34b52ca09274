"""Information-form fusion: Theorem 1, batching, multiple sensors, Monte Carlo, model-covariance rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from laif.common.covariance import CovarianceSettings, measurement_information, viewing_ray
from laif.common.fusion import (
    Observation,
    ellipsoid_enclosed,
    first_repetition_covariance,
    fit_residual_covariance,
    fuse,
    fuse_batch,
    model_covariance,
)
from laif.common.geometry import quat_wxyz_to_matrix, rotation_2d
from laif.common.reference import ZED2_HD720_PINHOLE

# Eigenvalues within a factor 1e3 of each other: well conditioned, so the
# enclosure margins are far above rounding.
EIGENVALUE = st.floats(min_value=1e-2, max_value=10.0)


@st.composite
def spd(draw: st.DrawFn, dim: int) -> np.ndarray:
    """Random SPD matrix: random rotation times bounded eigenvalues."""
    if dim == 2:
        rotation = rotation_2d(draw(st.floats(min_value=-math.pi, max_value=math.pi)))
    else:
        q = np.array(draw(st.lists(st.floats(min_value=-1.0, max_value=1.0), min_size=4, max_size=4)))
        if np.linalg.norm(q) < 0.1:
            q = np.array([1.0, 0.0, 0.0, 0.0])
        rotation = quat_wxyz_to_matrix(q)
    eig = np.array(draw(st.lists(EIGENVALUE, min_size=dim, max_size=dim)))
    return rotation @ np.diag(eig) @ rotation.T


@st.composite
def spd_family(draw: st.DrawFn, count: int) -> list[np.ndarray]:
    """``count`` random SPD matrices of one random dimension (2 or 3)."""
    dim = draw(st.sampled_from([2, 3]))
    return [draw(spd(dim)) for _ in range(count)]


def covariance_of(x1, Q, p_hat, sigma):
    return fuse(x1, Q, [Observation.from_covariance(p_hat, sigma)])


@settings(max_examples=150, deadline=None)
@given(spd_family(2))
def test_theorem_1_enclosure_and_volume(case):
    Q, sigma = case
    dim = Q.shape[0]
    _, P = covariance_of(np.zeros(dim), Q, np.ones(dim), sigma)
    assert ellipsoid_enclosed(P, Q) and ellipsoid_enclosed(P, sigma)
    # Strict: Q - P and Sigma - P are positive definite, so det P < both dets.
    assert np.linalg.eigvalsh(Q - P).min() > 0.0 and np.linalg.eigvalsh(sigma - P).min() > 0.0
    assert np.linalg.det(P) < min(np.linalg.det(Q), np.linalg.det(sigma))
    # And P is the textbook (Q^-1 + Sigma^-1)^-1.
    expected = np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(sigma))
    assert np.allclose(P, expected, rtol=1e-9, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(spd_family(3))
def test_multi_sensor_equals_sequential(case):
    Q, sigma_1, sigma_2 = case
    dim = Q.shape[0]
    x1, p1, p2 = np.zeros(dim), np.full(dim, 0.5), np.linspace(-1.0, 1.0, dim)
    obs = [Observation.from_covariance(p1, sigma_1), Observation.from_covariance(p2, sigma_2)]
    p_joint, P_joint = fuse(x1, Q, obs)
    p_mid, P_mid = fuse(x1, Q, obs[:1])
    p_seq, P_seq = fuse(p_mid, P_mid, obs[1:])
    assert np.allclose(P_joint, P_seq, rtol=1e-9, atol=1e-12)
    assert np.allclose(p_joint, p_seq, rtol=1e-9, atol=1e-12)


def test_enclosed_means_semidefinite_difference():
    assert ellipsoid_enclosed(np.diag([1.0, 2.0]), np.diag([1.0, 2.0]))
    assert ellipsoid_enclosed(np.diag([1.0, 2.0]), np.diag([1.5, 2.0]))
    assert not ellipsoid_enclosed(np.diag([1.0, 2.0]), np.diag([3.0, 1.9]))
    batch = ellipsoid_enclosed(np.stack([np.eye(3), 2 * np.eye(3)]), np.eye(3) * 1.5)
    assert batch.tolist() == [True, False]


def random_spd(rng: np.random.Generator, shape: tuple[int, ...], dim: int) -> np.ndarray:
    a = rng.normal(size=shape + (dim, dim))
    return a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_batched_equals_per_tick(dim):
    rng = np.random.default_rng(7)
    n, k = 40, 3
    x1 = rng.normal(size=(n, dim))
    Q = random_spd(rng, (n,), dim)
    points = rng.normal(size=(n, k, dim))
    info = np.linalg.inv(random_spd(rng, (n, k), dim))
    valid = rng.random((n, k)) < 0.5
    valid[0] = False
    points[~valid] = np.nan  # missing measurements may carry garbage
    p_star, P = fuse_batch(x1, Q, points, info, valid)
    for t in range(n):
        obs = [Observation(points[t, j], info[t, j]) for j in range(k) if valid[t, j]]
        p_t, P_t = fuse(x1[t], Q[t], obs)
        assert np.allclose(p_star[t], p_t, rtol=1e-12, atol=1e-14)
        assert np.allclose(P[t], P_t, rtol=1e-12, atol=1e-14)


def test_no_measurement_returns_prediction_exactly():
    rng = np.random.default_rng(8)
    x1, Q = rng.normal(size=(5, 3)), random_spd(rng, (5,), 3)
    p_star, P = fuse_batch(x1, Q, np.full((5, 1, 3), np.nan), np.full((5, 1, 3, 3), np.nan), np.zeros((5, 1), bool))
    assert np.array_equal(p_star, x1) and np.array_equal(P, Q)
    p_one, P_one = fuse(x1[0], Q[0], [])
    assert np.array_equal(p_one, x1[0]) and np.array_equal(P_one, Q[0])


def test_scalar_and_diagonal_closed_form():
    p_star, P = fuse(
        np.array([1.0]), np.array([[4.0]]), [Observation.from_covariance(np.array([3.0]), np.array([[1.0]]))]
    )
    assert P[0, 0] == pytest.approx(4.0 / 5.0)
    assert p_star[0] == pytest.approx((1.0 / 4.0 + 3.0) / (1.0 / 4.0 + 1.0))
    q, s = np.array([1e4, 2.0, 0.5]), np.array([0.01, 2.0, 4.0])
    x1, p = np.array([0.0, 1.0, 2.0]), np.array([1.0, -1.0, 0.0])
    p_star, P = fuse(x1, np.diag(q), [Observation.from_covariance(p, np.diag(s))])
    assert np.allclose(P, np.diag(q * s / (q + s)))
    assert np.allclose(p_star, (x1 / q + p / s) / (1 / q + 1 / s))


def test_monte_carlo_error_covariance_matches_P():
    rng = np.random.default_rng(9)
    n = 200_000
    truth = np.array([0.3, 0.1, 0.05])
    Q = random_spd(rng, (), 3) * 1e-2
    sigma = random_spd(rng, (), 3) * 1e-2
    x1 = truth + rng.multivariate_normal(np.zeros(3), Q, size=n)
    p_hat = truth + rng.multivariate_normal(np.zeros(3), sigma, size=n)
    info = np.broadcast_to(np.linalg.inv(sigma), (n, 1, 3, 3))
    p_star, P = fuse_batch(x1, np.broadcast_to(Q, (n, 3, 3)), p_hat[:, None, :], info)
    err = p_star - truth
    sample = err.T @ err / n
    # Gaussian errors: var of a sample covariance entry is (P_ii P_jj + P_ij^2) / n.
    se = np.sqrt((np.outer(np.diag(P[0]), np.diag(P[0])) + P[0] ** 2) / n)
    assert np.all(np.abs(sample - P[0]) <= 5 * se)
    assert np.abs(err.mean(axis=0)).max() < 5 * np.sqrt(np.diag(P[0]).max() / n)


def test_rank_deficient_information_keeps_model_information_along_ray():
    cam = CovarianceSettings()
    meas = measurement_information(
        np.array([[200.0, 500.0]]), np.array([np.nan]), ZED2_HD720_PINHOLE, cam, nominal_depth=0.8
    )
    rng = np.random.default_rng(10)
    Q = random_spd(rng, (), 3) * 1e-3
    x1 = np.array([0.1, 0.2, 0.9])
    p_star, P = fuse(x1, Q, [Observation(meas.point[0], meas.information[0])])
    ray = viewing_ray(np.array([200.0, 500.0]), ZED2_HD720_PINHOLE)
    info_p, info_q = np.linalg.inv(P), np.linalg.inv(Q)
    assert np.allclose(info_p @ ray, info_q @ ray, rtol=1e-8)
    assert ellipsoid_enclosed(P, Q)
    # Moving the missing-depth point along its ray changes nothing.
    shifted = Observation(meas.point[0] + 0.5 * ray, meas.information[0])
    p_shift, _ = fuse(x1, Q, [shifted])
    assert np.allclose(p_star, p_shift, atol=1e-9)


def test_first_repetition_and_model_rules():
    Q1 = first_repetition_covariance(4)
    assert Q1.shape == (4, 3, 3) and np.array_equal(Q1[2], 1e4 * np.eye(3))
    assert first_repetition_covariance(2, dim=2, sigma0=3.0)[0].tolist() == [[9.0, 0.0], [0.0, 9.0]]
    rng = np.random.default_rng(11)
    P = random_spd(rng, (300,), 3) * 1e-4
    residual = rng.normal(size=(300, 3)) * 1e-3
    paper = model_covariance(P, "paper")
    consistent = model_covariance(P, "consistent", residual, window=25)
    assert np.array_equal(paper, P)
    assert ellipsoid_enclosed(paper, consistent).all()
    assert np.all(np.linalg.eigvalsh(consistent - paper) > 0.0)


def test_fit_residual_covariance_is_windowed_mean_plus_floor():
    rng = np.random.default_rng(12)
    r = rng.normal(size=(50, 2))
    window, floor = 7, 1e-8
    q_fit = fit_residual_covariance(r, window=window, floor=floor)
    for t in (0, 2, 25, 49):
        lo, hi = max(0, t - window // 2), min(50, t - window // 2 + window)
        expected = np.mean([np.outer(x, x) for x in r[lo:hi]], axis=0) + floor * np.eye(2)
        assert np.allclose(q_fit[t], expected, rtol=1e-12, atol=1e-15)
    # A perfect fit still gives an SPD matrix.
    assert np.all(np.linalg.eigvalsh(fit_residual_covariance(np.zeros((10, 3)))) == pytest.approx(1e-8))


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="Q is not symmetric positive definite at ticks \\[1\\]"):
        fuse_batch(np.zeros((2, 3)), np.stack([np.eye(3), -np.eye(3)]), np.zeros((2, 1, 3)), np.zeros((2, 1, 3, 3)))
    with pytest.raises(ValueError, match="information must have shape"):
        fuse_batch(np.zeros((2, 3)), np.stack([np.eye(3)] * 2), np.zeros((2, 1, 3)), np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="finite"):
        fuse(np.zeros(2), np.eye(2), [Observation(np.array([np.nan, 0.0]), np.eye(2))])
    with pytest.raises(ValueError, match="observation 0 has point"):
        fuse(np.zeros(3), np.eye(3), [Observation(np.zeros(2), np.eye(2))])
    with pytest.raises(ValueError, match="rule"):
        model_covariance(np.stack([np.eye(3)]), "optimistic")
    with pytest.raises(ValueError, match="residual"):
        model_covariance(np.stack([np.eye(3)] * 3), "consistent", np.zeros((2, 3)))
    with pytest.raises(ValueError, match="window"):
        fit_residual_covariance(np.zeros((5, 3)), window=0)
    with pytest.raises(ValueError, match="sigma0"):
        first_repetition_covariance(3, sigma0=-1.0)
