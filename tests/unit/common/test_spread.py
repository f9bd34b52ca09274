"""The person's spread and the skill's posterior (common/spread.py): Monte Carlo against known spreads, the
closed form of the posterior, and its shrinking with every repetition."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from laif.common.spread import (
    PhaseObservations,
    estimate_spread,
    skill_posterior,
    smooth_along_phase,
    spread_rms_m,
    typical_size_m,
)

G, GRID_S = 200, 0.02
NOISE = np.diag([0.003, 0.003, 0.015]) ** 2
VAGUE_MEAN, VAGUE = np.zeros((G, 3)), np.broadcast_to(1e4 * np.eye(3), (G, 3, 3))


def true_spread() -> np.ndarray:
    """(G, 3, 3) a spread that varies along the phase: 4 to 12 mm along x, 6 mm along y, 1 mm along z."""
    tau = np.linspace(0.0, 1.0, G)
    sd = np.stack([0.008 + 0.004 * np.sin(3.0 * tau), np.full(G, 0.006), np.full(G, 0.001)], axis=1)
    return np.einsum("gi,ij->gij", sd**2, np.eye(3))


def repetitions(rng: np.random.Generator, spread: np.ndarray, count: int, observations: int = 70):
    """``count`` repetitions of a person with ``spread`` around a curve, each seen with NOISE at ``observations``
    random phases of the grid: their grid data (at those phases) and their observations."""
    tau = np.arange(G) * GRID_S
    mean = np.stack([np.sin(tau), np.cos(2.0 * tau), 0.1 * tau], axis=1)
    lam, eta, seen = [], [], []
    information = np.linalg.inv(NOISE)
    kernel = np.exp(-0.5 * (np.arange(-30, 31) / 10.0) ** 2)
    kernel /= np.sqrt(np.sum(kernel**2))
    for _ in range(count):
        # A deviation smooth along the phase, with the spread's covariance at each phase.
        white = rng.normal(size=(G + 60, 3))
        smooth = np.stack([np.convolve(white[:, i], kernel, "valid") for i in range(3)], axis=1)
        demo = mean + np.einsum("gij,gj->gi", np.sqrt(spread), smooth)
        at = np.sort(rng.choice(G, size=observations, replace=False))
        points = demo[at] + rng.multivariate_normal(np.zeros(3), NOISE, size=observations)
        seen.append(PhaseObservations(at * GRID_S, points, np.broadcast_to(NOISE, (observations, 3, 3)).copy()))
        grid_lam, grid_eta = np.zeros((G, 3, 3)), np.zeros((G, 3))
        grid_lam[at], grid_eta[at] = information, points @ information
        lam.append(grid_lam)
        eta.append(grid_eta)
    return np.array(lam), np.array(eta), seen, mean


def estimate(lam, eta, seen, prior_weight: float = 1.0):
    return estimate_spread(lam, eta, seen, GRID_S, 0.01, prior_weight, 12, 0.0005, VAGUE_MEAN, VAGUE)


def test_the_spread_of_many_repetitions_is_found_per_axis() -> None:
    """Monte Carlo: 12 trials of 10 repetitions; the spread per axis, on average, within 7 % of the truth with
    the prior's share (one repetition's worth of 10 mm against 10) where the camera resolves it (x, y: 3 mm noise
    against 6-12 mm); along z (15 mm noise against 1 mm) no more than the prior's share and the noise's."""
    rng = np.random.default_rng(0)
    truth = true_spread()
    found = []
    for _ in range(12):
        result = estimate(*repetitions(rng, truth, 10)[:3])
        found.append(np.sqrt(np.mean(np.diagonal(result.spread_m2, axis1=1, axis2=2), axis=0)))
    mean = np.mean(found, axis=0)
    expected = np.sqrt((0.01**2 + 10 * np.mean(np.diagonal(truth, axis1=1, axis2=2), axis=0)) / 11)
    np.testing.assert_allclose(mean[:2], expected[:2], rtol=0.07)
    assert mean[2] < 0.006  # prior 10 mm with weight 1 of 10 repetitions: about 3 mm, plus the noise's share


def test_one_repetition_says_nothing_of_the_spread() -> None:
    lam, eta, seen, _ = repetitions(np.random.default_rng(1), true_spread(), 1)
    result = estimate(lam, eta, seen)
    np.testing.assert_allclose(result.spread_m2, np.broadcast_to(1e-4 * np.eye(3), (G, 3, 3)))
    assert np.all(result.dof == 1.0)


def test_a_person_who_never_varies_has_the_floor_and_the_prior_only() -> None:
    lam, eta, seen, _ = repetitions(np.random.default_rng(2), np.zeros((G, 3, 3)), 10)
    result = estimate(lam, eta, seen, prior_weight=0.2)
    lateral = np.sqrt(np.mean(np.diagonal(result.spread_m2, axis1=1, axis2=2), axis=0))[:2]
    assert np.all(lateral < 0.003)  # prior: sqrt(0.2 / 10.2) * 10 mm = 1.4 mm, plus the estimate's noise
    assert np.all(np.linalg.eigvalsh(result.spread_m2) >= 0.0005**2 * (1 - 1e-9))


def test_the_skill_s_mean_is_found_and_its_uncertainty_covers_its_error() -> None:
    rng = np.random.default_rng(3)
    errors = []
    for _ in range(10):
        lam, eta, seen, mean = repetitions(rng, true_spread(), 6)
        result = estimate(lam, eta, seen)
        errors.append(
            np.einsum(
                "gi,gij,gj->g", result.mean_m - mean, np.linalg.inv(result.mean_covariance_m2), result.mean_m - mean
            )
        )
    # NEES of the skill's mean (expectation 3): consistent, within the estimate's sampling.
    assert 1.5 < np.mean(errors) < 6.0


def test_the_posterior_is_the_closed_form_of_independent_repetitions() -> None:
    """With full-rank data: M = (M0^-1 + sum (S + R_j)^-1)^-1 and mu = M (M0^-1 mu0 + sum (S + R_j)^-1 y_j)."""
    rng = np.random.default_rng(4)
    S = np.diag([4e-5, 2e-5, 1e-6])[None]
    R = [np.diag(rng.uniform(1e-6, 1e-4, 3)) for _ in range(4)]
    y = rng.normal(size=(4, 3)) * 0.01
    lam = np.array([np.linalg.inv(r)[None] for r in R])
    eta = np.array([(np.linalg.inv(r) @ v)[None] for r, v in zip(R, y, strict=True)])
    mean, M = skill_posterior(lam, eta, S, np.zeros((1, 3)), np.eye(3)[None] * 1e4)
    weights = [np.linalg.inv(S[0] + r) for r in R]
    expected_M = np.linalg.inv(np.eye(3) * 1e-4 + sum(weights))
    np.testing.assert_allclose(M[0], expected_M, rtol=1e-9)
    np.testing.assert_allclose(mean[0], expected_M @ sum(w @ v for w, v in zip(weights, y, strict=True)), rtol=1e-9)


def test_a_missing_depth_gives_the_skill_no_information_along_its_ray() -> None:
    ray = np.array([0.0, 0.6, 0.8])
    information = (np.eye(3) - np.outer(ray, ray)) / 0.003**2  # rank 2: nothing along the ray
    S = (0.005**2 * np.eye(3))[None]
    _, M = skill_posterior(information[None, None], np.zeros((1, 1, 3)), S, np.zeros((1, 3)), np.eye(3)[None] * 1e4)
    assert ray @ M[0] @ ray == pytest.approx(1e4, rel=1e-6)
    assert np.linalg.eigvalsh(M[0])[0] < 0.006**2


@settings(max_examples=40, deadline=None)
@given(st.integers(min_value=0, max_value=2**31 - 1), st.integers(min_value=1, max_value=6))
def test_another_repetition_never_makes_the_skill_less_certain(seed: int, count: int) -> None:
    """For a given spread, the skill's covariance after J + 1 repetitions is enclosed by that after J (its
    ellipsoid in every direction: Theorem 1 for the skill), whatever the repetitions saw."""
    rng = np.random.default_rng(seed)
    S = np.broadcast_to(np.diag(rng.uniform(1e-6, 1e-4, 3)), (5, 3, 3))
    lam = np.zeros((count + 1, 5, 3, 3))
    for j in range(count + 1):
        basis = rng.normal(size=(5, 3, 2 if rng.random() < 0.3 else 3))
        lam[j] = basis @ np.swapaxes(basis, -1, -2) * 1e4
    eta = rng.normal(size=(count + 1, 5, 3))
    _, before = skill_posterior(
        lam[:count], eta[:count], S, np.zeros((5, 3)), np.broadcast_to(1e4 * np.eye(3), (5, 3, 3))
    )
    _, after = skill_posterior(lam, eta, S, np.zeros((5, 3)), np.broadcast_to(1e4 * np.eye(3), (5, 3, 3)))
    assert np.all(np.linalg.eigvalsh(before - after) >= -1e-9 * np.abs(np.linalg.eigvalsh(before)).max())


def test_smoothing_keeps_the_spread_positive_definite_and_a_constant_as_it_is() -> None:
    rng = np.random.default_rng(5)
    basis = rng.normal(size=(50, 3, 3))
    spd = basis @ np.swapaxes(basis, -1, -2) + 1e-6 * np.eye(3)
    assert np.all(np.linalg.eigvalsh(smooth_along_phase(spd, 4)) > 0)
    constant = np.broadcast_to(np.diag([1.0, 2.0, 3.0]), (50, 3, 3))
    np.testing.assert_allclose(smooth_along_phase(constant, 7), constant)
    assert spread_rms_m(constant) == pytest.approx(np.sqrt(6.0))
    assert typical_size_m(np.concatenate([constant, np.broadcast_to(1e6 * np.eye(3), (3, 3, 3))])) == pytest.approx(
        np.sqrt(6.0)
    )
