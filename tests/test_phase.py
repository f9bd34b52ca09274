"""The phase filter of laif.common.phase: its operators, its likelihood, and the phase it recovers
from a person who starts late or early, pauses, and moves at 0.6x to 1.6x the model's pace."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from laif.common.human import VariedDemonstration, warp_coefficients
from laif.common.phase import PhaseFilter, PhaseModel, PhaseSettings, log_likelihood, smooth_phase, transition
from laif.common.scene import TablePath

TICK_S = 0.002
PATH = TablePath()
OBSERVATION_PERIOD_S = 1.0 / 30.0


def path_model(covariance_m: float = 0.002, settings: PhaseSettings = PhaseSettings()) -> PhaseModel:
    t = np.arange(0.0, PATH.duration_s + TICK_S / 2, TICK_S)
    return PhaseModel.from_model(PATH.position(t), np.tile(np.eye(3) * covariance_m**2, (t.size, 1, 1)),
                                 TICK_S, settings)


MODEL = path_model()


def random_belief(rng: np.random.Generator) -> np.ndarray:
    belief = rng.random(MODEL.initial_belief.shape) ** 4
    return belief / belief.sum()


@settings(max_examples=30, deadline=None)
@given(dt=st.floats(0.0, 3.0), seed=st.integers(0, 2**32 - 1))
def test_the_transition_and_its_adjoint_agree(dt: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, y = random_belief(rng), rng.normal(size=MODEL.initial_belief.shape)
    forward = float(np.sum(transition(x, MODEL, dt) * y))
    backward = float(np.sum(x * transition(y, MODEL, dt, adjoint=True)))
    assert forward == pytest.approx(backward, rel=1e-10, abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(dt=st.floats(0.0, 3.0), seed=st.integers(0, 2**32 - 1))
def test_the_transition_keeps_the_belief_a_distribution(dt: float, seed: int) -> None:
    moved = transition(random_belief(np.random.default_rng(seed)), MODEL, dt)
    assert moved.min() >= 0.0
    assert moved.sum() == pytest.approx(1.0, rel=1e-12)


def test_the_belief_moves_at_its_rate() -> None:
    """A point mass at phase 1 s and rate 1 is, 0.4 s later, centred at 1.4 s with that rate
    (the shift splits mass linearly and the walks are symmetric, so the means are exact)."""
    quiet = path_model(settings=PhaseSettings(rate_jump_per_s=0.0))
    belief = np.zeros_like(quiet.initial_belief)
    rate = int(np.argmin(np.abs(quiet.rate - 1.0)))
    belief[rate, int(np.argmin(np.abs(quiet.phase_s - 1.0)))] = 1.0
    moved = transition(belief, quiet, 0.4)
    over_phase = moved.sum(axis=0)
    assert over_phase @ quiet.phase_s == pytest.approx(1.4, abs=1e-9)
    assert moved.sum(axis=1) @ quiet.rate == pytest.approx(1.0, abs=1e-12)
    # It spread by at least the phase walk's variance (the linear split of the shift adds to it).
    variance = over_phase @ (quiet.phase_s - 1.4) ** 2
    assert variance >= PhaseSettings().phase_walk_s_per_sqrt_s**2 * 0.4 * (1 - 1e-9)


def test_the_likelihood_is_the_gaussian_of_the_prediction_plus_the_measurement() -> None:
    """Full-rank information: differences between cells equal those of N(p; x1, Q' + L^-1)."""
    rng = np.random.default_rng(3)
    covariance = rng.normal(size=(3, 3)) * 0.01
    covariance = covariance @ covariance.T + 1e-4 * np.eye(3)
    information = np.linalg.inv(covariance)
    point = MODEL.mean_m[MODEL.phase_s.size // 2] + rng.normal(scale=0.01, size=3)
    log_l = log_likelihood(MODEL, point, information)
    exact = np.array([multivariate_normal.logpdf(point, MODEL.mean_m[c], MODEL.covariance_m2[c] + covariance)
                      for c in range(MODEL.phase_s.size)])
    np.testing.assert_allclose(log_l - log_l[0], exact - exact[0], rtol=1e-9, atol=1e-9)


def test_an_observation_without_depth_says_nothing_along_its_ray() -> None:
    """Rank-2 information: the likelihood ignores a displacement along the ray, and is the limit of
    full-rank information whose eigenvalue along the ray goes to zero."""
    ray = np.array([0.3, -0.2, 0.93])
    ray /= np.linalg.norm(ray)
    lateral = (np.eye(3) - np.outer(ray, ray)) / 0.01**2
    point = MODEL.mean_m[MODEL.phase_s.size // 2] + np.array([0.004, -0.003, 0.002])
    log_l = log_likelihood(MODEL, point, lateral)
    shifted = log_likelihood(MODEL, point + 0.25 * ray, lateral)
    np.testing.assert_allclose(shifted, log_l, rtol=1e-9, atol=1e-9)
    nearly = log_likelihood(MODEL, point, lateral + 1e-9 * np.outer(ray, ray))
    np.testing.assert_allclose(nearly - nearly[0], log_l - log_l[0], atol=1e-5)


def observe(demonstration: VariedDemonstration | Callable[[np.ndarray], np.ndarray],
            reference_time: Callable[[np.ndarray], np.ndarray], end_s: float, sigma_m: float = 0.01,
            seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy observations at 30 Hz: times, points, information, and the true reference time."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, end_s, OBSERVATION_PERIOD_S)
    position = demonstration.position(t) if isinstance(demonstration, VariedDemonstration) else demonstration(t)
    points = position + rng.normal(scale=sigma_m, size=position.shape)
    return t, points, np.tile(np.eye(3) / sigma_m**2, (t.size, 1, 1)), reference_time(t)


def path_errors(t: np.ndarray, points: np.ndarray, information: np.ndarray,
                tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """How far the model's point at the estimated phase is from the one at the true phase (m), live and
    smoothed, and the final end probability. (At rest every phase looks the same, and costs nothing.)"""
    live = PhaseFilter(MODEL)
    estimates = [live.observe(t[k], points[k], information[k]) for k in range(t.size)]
    smoothed = smooth_phase(MODEL, t, points, information).phase_s
    truth = PATH.position(tau)

    def error(phase: np.ndarray) -> np.ndarray:
        return np.linalg.norm(PATH.position(phase) - truth, axis=1)

    return error(np.array([e.phase_s for e in estimates])), error(smoothed), estimates[-1].end_probability


@settings(max_examples=6, deadline=None)
@given(pace=st.floats(0.6, 1.6), delay=st.floats(-0.3, 0.8), warp=st.floats(0.0, 0.3), seed=st.integers(0, 1000))
def test_the_phase_of_a_person_at_another_pace_is_recovered(pace: float, delay: float, warp: float,
                                                            seed: int) -> None:
    demo = VariedDemonstration(PATH, pace=pace, start_delay_s=delay, warp_fraction=warp,
                               warp_coefficients=warp_coefficients(3, np.random.default_rng(seed)))
    t, points, information, tau = observe(demo, demo.reference_time, demo.duration_s + 1.0, seed=seed)
    live, smoothed, end = path_errors(t, points, information, tau)
    assert np.sqrt(np.mean(live**2)) < 0.005
    assert np.sqrt(np.mean(smoothed**2)) < 0.003
    assert smoothed.max() < 0.01
    assert end > 0.5


def test_a_pause_holds_the_phase() -> None:
    """The person stops for 1.5 s half way and goes on: the phase holds during the pause and catches up."""
    def reference_time(t: np.ndarray) -> np.ndarray:
        return np.clip(np.where(t < 4.0, t, np.where(t < 5.5, 4.0, t - 1.5)), 0.0, PATH.duration_s)

    t, points, information, tau = observe(lambda t: PATH.position(reference_time(t)), reference_time, 10.5)
    live, smoothed, end = path_errors(t, points, information, tau)
    assert np.sqrt(np.mean(smoothed**2)) < 0.003
    assert np.sqrt(np.mean(live**2)) < 0.005
    assert end > 0.5


def test_the_end_is_not_claimed_half_way() -> None:
    demo = VariedDemonstration(PATH, pace=0.7)
    t, points, information, _ = observe(demo, demo.reference_time, demo.duration_s / 2)
    live = PhaseFilter(MODEL)
    for k in range(t.size):
        estimate = live.observe(t[k], points[k], information[k])
    assert estimate.end_probability < 0.01
    assert estimate.rate == pytest.approx(0.7, abs=0.2)


def test_without_observations_the_phase_runs_on_at_its_rate() -> None:
    """An occlusion: after 3 s of observations at pace 1.3, the phase extrapolates at about 1.3."""
    demo = VariedDemonstration(PATH, pace=1.3)
    t, points, information, _ = observe(demo, demo.reference_time, 3.0)
    live = PhaseFilter(MODEL)
    for k in range(t.size):
        live.observe(t[k], points[k], information[k])
    assert live.phase_at(t[-1] + 1.0) == pytest.approx(float(demo.reference_time(np.array([t[-1] + 1.0]))[0]),
                                                        abs=0.25)
    live.predict(t[-1] + 1.0)
    assert live.estimate().phase_s == pytest.approx(live.phase_at(t[-1] + 1.0), abs=0.05)


def test_smoothing_rejects_times_going_back() -> None:
    with pytest.raises(ValueError, match="non-decreasing"):
        smooth_phase(MODEL, np.array([0.0, 0.2, 0.1]), np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)))
