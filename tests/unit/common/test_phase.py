"""The phase filter of laif.common.phase: its operators, its likelihood, the model's covariance on the
grid, one live update as one call, and the phase it recovers from a person who starts late or early,
pauses, moves at 0.6x to 1.6x the model's pace, or repeats a model with holes in its covariance."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal

from laif.common.human import VariedDemonstration, warp_coefficients
from laif.common.phase import (
    PhaseFilter,
    PhaseModel,
    PhaseSettings,
    _summary,
    _transition,
    _weigh,
    log_likelihood,
    smooth_phase,
    transition,
    window_covariance,
    window_mean,
)
from laif.common.scene import TablePath

TICK_S = 0.002
PATH = TablePath()
OBSERVATION_PERIOD_S = 1.0 / 30.0


def path_model(covariance_m: float = 0.002, settings: PhaseSettings = PhaseSettings()) -> PhaseModel:  # noqa: B008 - a frozen model: one shared default is safe
    t = np.arange(0.0, PATH.duration_s + TICK_S / 2, TICK_S)
    return PhaseModel.from_model(
        PATH.position(t), np.tile(np.eye(3) * covariance_m**2, (t.size, 1, 1)), TICK_S, settings
    )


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
    assert variance >= PhaseSettings().phase_walk_s_per_sqrt_s ** 2 * 0.4 * (1 - 1e-9)


def test_the_likelihood_is_the_gaussian_of_the_prediction_plus_the_measurement() -> None:
    """Full-rank information: differences between cells equal those of N(p; x1, Q' + L^-1)."""
    rng = np.random.default_rng(3)
    covariance = rng.normal(size=(3, 3)) * 0.01
    covariance = covariance @ covariance.T + 1e-4 * np.eye(3)
    information = np.linalg.inv(covariance)
    point = MODEL.mean_m[MODEL.phase_s.size // 2] + rng.normal(scale=0.01, size=3)
    log_l = log_likelihood(MODEL, point, information)
    exact = np.array(
        [
            multivariate_normal.logpdf(point, MODEL.mean_m[c], MODEL.covariance_m2[c] + covariance)
            for c in range(MODEL.phase_s.size)
        ]
    )
    np.testing.assert_allclose(log_l - log_l[0], exact - exact[0], rtol=1e-9, atol=1e-9)


def random_spd(rng: np.random.Generator, scale: float) -> np.ndarray:
    factor = rng.normal(size=(3, 3)) * scale
    return factor @ factor.T + 1e-3 * scale**2 * np.eye(3)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    rank=st.sampled_from([2, 3]),
    scale=st.floats(1e-3, 1.0),
    weight=st.sampled_from([1.0, 0.1, 0.0]),
)
@example(seed=3374817, rank=2, scale=1.0, weight=0.1)  # d^T L d = 707 for a likelihood of -1.3
def test_the_likelihood_is_the_information_form_for_any_model_and_observation(
    seed: int, rank: int, scale: float, weight: float
) -> None:
    """Whatever the cells' covariances (here spanning three orders of magnitude) and an information of
    rank 2 or 3, the kernel (by the matrix inversion lemma) is ``-1/2 d^T (I + L Q')^-1 L d - w/2 log det(I
    + L Q')`` evaluated directly, cell by cell (not only up to a constant); ``w = 1`` is the Gaussian."""
    rng = np.random.default_rng(seed)
    cells = 7
    x1 = rng.normal(scale=0.1, size=(cells, 3))
    Q = np.stack([random_spd(rng, scale * 10.0 ** rng.uniform(-1.5, 1.5)) for _ in range(cells)])
    model = PhaseModel.from_model(
        x1, Q, 1.0, PhaseSettings(late_start_max_s=0.0, cell_s=1.0, covariance_window_s=0.0, log_det_weight=weight)
    )
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0][:, :rank]
    information = basis @ np.diag(rng.uniform(1.0, 1e4, size=rank)) @ basis.T
    point = rng.normal(scale=0.1, size=3)
    expected, quadratic = [], []
    for c in range(model.phase_s.size):
        a = np.eye(3) + information @ model.covariance_m2[c]
        d = point - model.mean_m[c]
        expected.append(-0.5 * d @ np.linalg.solve(a, information @ d) - 0.5 * weight * np.linalg.slogdet(a)[1])
        quadratic.append(d @ information @ d)
    # The lemma's d^T L d - (L d)^T M^-1 (L d) cancels digits of d^T L d (up to about 1e3 here, for a likelihood
    # of order 1): the error is bounded relative to that term, not to the result.
    np.testing.assert_allclose(
        log_likelihood(model, point, information), expected, rtol=1e-7, atol=1e-8 * max(1.0, max(quadratic))
    )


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


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), half_width=st.integers(0, 6), spread=st.floats(0.0, 4.0))
def test_the_window_covariance_is_the_harmonic_mean(seed: int, half_width: int, spread: float) -> None:
    """SPD; its inverse is the mean of the inverses over the window; below the arithmetic mean in the
    Loewner order; and a constant covariance comes back unchanged."""
    rng = np.random.default_rng(seed)
    Q = np.stack([random_spd(rng, 10.0 ** rng.uniform(-spread, 0.0)) for _ in range(20)])
    index = np.arange(20)
    harmonic = window_covariance(Q, index, half_width)
    assert np.linalg.eigvalsh(harmonic).min() > 0.0
    for c in (0, 9, 19):
        window = slice(max(c - half_width, 0), min(c + half_width + 1, 20))
        np.testing.assert_allclose(np.linalg.inv(harmonic[c]), np.linalg.inv(Q[window]).mean(axis=0), rtol=1e-9)
    gap = window_mean(Q, index, half_width) - harmonic
    scale = np.abs(window_mean(Q, index, half_width)).max()
    assert np.linalg.eigvalsh(0.5 * (gap + gap.transpose(0, 2, 1))).min() >= -1e-12 * scale
    constant = np.tile(Q[:1], (20, 1, 1))
    np.testing.assert_allclose(window_covariance(constant, index, half_width), constant, rtol=1e-10)


def test_a_depth_hole_takes_its_neighbours_precision() -> None:
    """A tick left at sigma0 = 100 m along a ray (the previous repetition saw no depth there) costs a cell
    nothing once averaged with its neighbours: the cell's covariance is about theirs."""
    ray = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    Q = np.tile(np.eye(3) * 0.002**2, (101, 1, 1))
    Q[45:56] += 100.0**2 * np.outer(ray, ray)
    harmonic = window_covariance(Q, np.array([50]), 50)[0]
    assert np.sqrt(ray @ harmonic @ ray) < 0.0025
    assert np.sqrt(ray @ window_covariance(Q, np.array([50]), 0)[0] @ ray) > 99.0


def test_one_live_update_is_the_transition_the_likelihood_and_the_weighing() -> None:
    """The filter's single compiled call equals the pieces one after the other, with and without a step
    and for an observation without depth."""
    rng = np.random.default_rng(7)
    live = PhaseFilter(MODEL)
    belief, t_s = MODEL.initial_belief.copy(), 0.0
    ray = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    for step, rank in ((0.0, 3), (0.072, 3), (0.3, 2), (0.0, 2), (0.04, 3)):
        t_s += step
        point = PATH.position(np.array([t_s]))[0] + rng.normal(scale=0.005, size=3)
        information = np.eye(3) / 0.005**2 if rank == 3 else (np.eye(3) - np.outer(ray, ray)) / 0.005**2
        estimate = live.observe(t_s, point, information)
        belief, _ = _weigh(transition(belief, MODEL, step), log_likelihood(MODEL, point, information))
        np.testing.assert_allclose(live.belief, belief, rtol=1e-9, atol=1e-300)
        expected = _summary(belief, MODEL.phase_s, MODEL.rate, MODEL.end_from)
        np.testing.assert_allclose(
            [estimate.phase_s, estimate.phase_std_s, estimate.rate, estimate.end_probability],
            expected,
            rtol=1e-9,
            atol=1e-12,
        )
        assert estimate.t_s == pytest.approx(t_s)
    live.predict(t_s + 0.5)
    np.testing.assert_allclose(live.belief, transition(belief, MODEL, 0.5), rtol=1e-9, atol=1e-300)


def observe(
    demonstration: VariedDemonstration | Callable[[np.ndarray], np.ndarray],
    reference_time: Callable[[np.ndarray], np.ndarray],
    end_s: float,
    sigma_m: float = 0.01,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy observations at 30 Hz: times, points, information, and the true reference time."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, end_s, OBSERVATION_PERIOD_S)
    position = demonstration.position(t) if isinstance(demonstration, VariedDemonstration) else demonstration(t)
    points = position + rng.normal(scale=sigma_m, size=position.shape)
    return t, points, np.tile(np.eye(3) / sigma_m**2, (t.size, 1, 1)), reference_time(t)


def path_errors(
    t: np.ndarray, points: np.ndarray, information: np.ndarray, tau: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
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
def test_the_phase_of_a_person_at_another_pace_is_recovered(pace: float, delay: float, warp: float, seed: int) -> None:
    demo = VariedDemonstration(
        PATH,
        pace=pace,
        start_delay_s=delay,
        warp_fraction=warp,
        warp_coefficients=warp_coefficients(3, np.random.default_rng(seed)),
    )
    t, points, information, tau = observe(demo, demo.reference_time, demo.duration_s + 1.0, seed=seed)
    live, smoothed, end = path_errors(t, points, information, tau)
    assert np.sqrt(np.mean(live**2)) < 0.005
    assert np.sqrt(np.mean(smoothed**2)) < 0.003
    assert smoothed.max() < 0.01
    assert end > 0.5


def holed_model(settings: PhaseSettings = PhaseSettings()) -> PhaseModel:  # noqa: B008 - a frozen model: one shared default is safe
    """The path's model with a 72 ms depth hole every 0.4 s: sigma0 = 100 m along a camera ray there, as a
    repetition that lost the depth in a frame leaves its ticks."""
    t = np.arange(0.0, PATH.duration_s + TICK_S / 2, TICK_S)
    ray = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    Q = np.tile(np.eye(3) * 0.002**2, (t.size, 1, 1))
    Q[(t % 0.4) < 0.072] += 100.0**2 * np.outer(ray, ray)
    return PhaseModel.from_model(PATH.position(t), Q, TICK_S, settings)


def test_holes_in_the_model_do_not_hold_the_phase_back() -> None:
    """With each tick's own covariance a hole charges its cells ~7 nats per observation whatever is
    observed, so the belief waits in front of every hole; averaged, the phase runs with the person."""
    demo = VariedDemonstration(PATH, pace=1.0)
    t, points, information, tau = observe(demo, demo.reference_time, demo.duration_s + 1.0)
    truth = PATH.position(tau)

    def live_error(model: PhaseModel) -> float:
        live = PhaseFilter(model)
        phases = np.array([live.observe(t[k], points[k], information[k]).phase_s for k in range(t.size)])
        return float(np.sqrt(np.mean(np.sum((PATH.position(phases) - truth) ** 2, axis=1))))

    # With the Gaussian's normalisation (weight 1) the window is what keeps the phase running...
    gaussian = PhaseSettings(log_det_weight=1.0)
    averaged = live_error(holed_model(gaussian))
    own = live_error(holed_model(gaussian.model_copy(update={"covariance_window_s": 0.0})))
    assert averaged < 0.005
    assert own > 1.5 * averaged
    # ...and with the default weight (0.1) the phase runs with the person as well.
    assert live_error(holed_model()) < 0.005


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
    assert live.phase_at(t[-1] + 1.0) == pytest.approx(float(demo.reference_time(np.array([t[-1] + 1.0]))[0]), abs=0.25)
    live.predict(t[-1] + 1.0)
    assert live.estimate().phase_s == pytest.approx(live.phase_at(t[-1] + 1.0), abs=0.05)


def test_smoothing_rejects_times_going_back() -> None:
    with pytest.raises(ValueError, match="non-decreasing"):
        smooth_phase(MODEL, np.array([0.0, 0.2, 0.1]), np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1)))


@settings(max_examples=30, deadline=None)
@given(dt=st.floats(0.0, 3.0), seed=st.integers(0, 2**32 - 1))
def test_the_two_sweep_transition_is_the_operator_product(dt: float, seed: int) -> None:
    """The live filter's forward step (shift and phase walk per row, then rate walk and jump) equals the
    operators applied one by one, for any step (several blur passes from about 0.1 s on)."""
    belief = random_belief(np.random.default_rng(seed))
    reference = _transition(
        belief,
        dt,
        MODEL.rate,
        MODEL.cell_s,
        MODEL.rate_walk_cells2_per_s,
        MODEL.phase_walk_cells2_per_s,
        MODEL.rate_jump_per_s,
        MODEL.jump_target,
        False,
    )
    np.testing.assert_allclose(transition(belief, MODEL, dt), reference, rtol=1e-10, atol=1e-15)
