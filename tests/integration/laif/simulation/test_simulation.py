"""The offline simulation: the planar reference study and the 3-D experiment, with the claims they must show."""

from __future__ import annotations

import numpy as np
import pytest

from laif.common.human import scheduled_repetitions
from laif.common.scene import TablePath
from laif.simulation.metrics import motion_end_s
from laif.simulation.paper2d import Paper2DRepetition, Paper2DSettings, ground_truth, noise_burst, simulate_paper2d
from laif.simulation.paper3d import Paper3DRepetition, Paper3DSettings, simulate_paper3d

REPS = 10


@pytest.fixture(scope="module")
def default_active() -> list[Paper2DRepetition]:
    return simulate_paper2d(REPS, Paper2DSettings(), active=True, seed=3)


@pytest.fixture(scope="module")
def default_passive() -> list[Paper2DRepetition]:
    return simulate_paper2d(REPS, Paper2DSettings(), active=False, seed=3)


def test_ground_truth_is_the_reference_curve() -> None:
    t = np.array([0.0, 9.0, 10.0])
    pd = ground_truth(t)
    # s(0) = 0.5, s(9) = s(10) = -0.3.
    np.testing.assert_allclose(pd[0], [0.5 + 0.5 + 0.2, -1.3 * 0.5 - 0.2])
    np.testing.assert_allclose(pd[1], [0.5 * np.cos(1.8 * np.pi) - 0.3 + 0.2, 1.3 * 0.3 - 0.2])
    np.testing.assert_allclose(pd[2], [0.5 * np.cos(2.0 * np.pi) - 0.3 + 0.2, 1.3 * 0.3 - 0.2])


def test_noise_burst_draws_every_40th_step_and_holds() -> None:
    settings = Paper2DSettings()
    noise = noise_burst(settings, 10001, np.random.default_rng(0))
    t = np.arange(10001) * settings.model.tick_s
    assert not noise[(t <= 3.0) | (t >= 3.5)].any()
    nonzero = np.flatnonzero(np.any(noise != 0.0, axis=1))
    # The first draw is at 1-based step 3030 (t = 3.029 s); each is held for 40 steps.
    assert nonzero[0] + 1 == 3030
    changes = np.flatnonzero(np.any(np.diff(noise, axis=0) != 0.0, axis=1)) + 1
    assert set(np.diff(changes[:-1])) == {40}
    assert not noise_burst(Paper2DSettings(noise=False), 10001, np.random.default_rng(0)).any()


def test_error_does_not_grow_with_repetitions(default_active: list[Paper2DRepetition]) -> None:
    rms = [r.report.rms_error_m for r in default_active]
    assert rms[REPS - 1] <= rms[1]
    assert max(rms[1:]) < 0.5 * rms[0]


def test_estimate_is_never_overconfident(default_active: list[Paper2DRepetition]) -> None:
    for rep in default_active:
        assert rep.report.nees_mean <= 2 * 2, rep.report


def test_active_sensor_beats_the_fixed_one(
    default_active: list[Paper2DRepetition], default_passive: list[Paper2DRepetition]
) -> None:
    for active, passive in zip(default_active[1:], default_passive[1:], strict=True):
        assert active.report.mean_det_P <= passive.report.mean_det_P / 10, (active.report, passive.report)
    assert all(r.report.sensor_rotation_rad == 0.0 for r in default_passive)


def test_theorem_1_holds_at_every_tick(default_active: list[Paper2DRepetition]) -> None:
    for rep in default_active:
        det_p, det_q = np.linalg.det(rep.P), np.linalg.det(rep.Q)
        assert np.all(det_p < det_q)


def test_first_repetition_turns_nothing_and_the_second_turns(default_active: list[Paper2DRepetition]) -> None:
    # Q = sigma0^2 I is isotropic: no orientation is better, so the sensor stays.
    assert default_active[0].report.sensor_rotation_rad < 1e-9
    assert default_active[1].report.sensor_rotation_rad > 0.5


def test_simulation_is_deterministic_for_a_seed() -> None:
    first = simulate_paper2d(2, Paper2DSettings(), seed=11)
    again = simulate_paper2d(2, Paper2DSettings(), seed=11)
    other = simulate_paper2d(2, Paper2DSettings(), seed=12)
    assert [r.report for r in first] == [r.report for r in again]
    np.testing.assert_array_equal(first[1].estimate_m, again[1].estimate_m)
    assert first[1].report != other[1].report


def test_without_noise_the_error_is_the_model_share_of_the_prediction_error() -> None:
    # Exact measurements: p* - p = P Q^-1 (x1 - p), the closed form of eq. (2).
    [rep] = simulate_paper2d(1, Paper2DSettings(noise=False), seed=0)
    expected = np.einsum("nij,njk,nk->ni", rep.P, np.linalg.inv(rep.Q), rep.prediction_m - rep.truth_m)
    np.testing.assert_allclose(rep.estimate_m - rep.truth_m, expected, atol=1e-12)
    assert rep.report.rms_error_m < 0.01 * np.sqrt(np.mean(np.sum((rep.prediction_m - rep.truth_m) ** 2, axis=1)))


def test_paper_options_run_the_reference_configuration() -> None:
    settings = Paper2DSettings.paper()
    assert (settings.control.gradient, settings.control.objective, settings.control.gain, settings.model.rule) == (
        "paper",
        "det",
        400.0,
        "paper",
    )
    reps = simulate_paper2d(3, settings, seed=3)
    # Q = previous P: the model covariance is exactly the previous fused covariance.
    np.testing.assert_array_equal(reps[2].Q, reps[1].P)
    assert reps[1].report.mean_det_P < reps[0].report.mean_det_P


@pytest.fixture(scope="module")
def occlusion_runs() -> tuple[list[Paper3DRepetition], list[Paper3DRepetition]]:
    """On the paper's assumptions (a person who repeats exactly, the assumed noise), where its Fig. 3 is."""
    settings = Paper3DSettings.paper_assumptions()
    return (
        simulate_paper3d(3, "occlusion", settings, active=True, seed=1),
        simulate_paper3d(3, "occlusion", settings, active=False, seed=1),
    )


def test_paper3d_active_beats_passive_and_repairs_the_occluded_segment(
    occlusion_runs: tuple[list[Paper3DRepetition], list[Paper3DRepetition]],
) -> None:
    active, passive = occlusion_runs
    assert active[0].hidden.any(), "the occluder must hide part of the first repetition"
    for rep in (1, 2):
        assert active[rep].report.mean_det_P * 3 <= passive[rep].report.mean_det_P
    assert active[1].rms_error_occluded_m <= 0.5 * active[0].rms_error_occluded_m
    assert active[2].report.sensor_rotation_rad < active[1].report.sensor_rotation_rad


def test_paper3d_camera_stays_above_the_minimum_height(
    occlusion_runs: tuple[list[Paper3DRepetition], list[Paper3DRepetition]],
) -> None:
    for rep in occlusion_runs[0]:
        assert rep.camera_position_m[:, 2].min() >= Paper3DSettings().min_camera_height_m - 1e-6


@pytest.fixture(scope="module")
def slow_and_late() -> dict[str, list[Paper3DRepetition]]:
    """Repetition 2 at pace 0.7 starting 0.3 s early, repetition 3 at pace 1.3 starting 0.8 s late, both
    warped; against the same person; with and without alignment."""
    people = scheduled_repetitions(TablePath(), ((0.7, -0.3), (1.3, 0.8)), 0.3, np.random.default_rng(5))
    aligned = Paper3DSettings()
    return {
        "same": simulate_paper3d(3, "no_occlusion", aligned, seed=2),
        "aligned": simulate_paper3d(3, "no_occlusion", aligned, seed=2, people=people),
        "clock": simulate_paper3d(3, "no_occlusion", aligned.with_repetition(align=False), seed=2, people=people),
    }


def test_alignment_keeps_a_person_at_another_pace_as_accurate_as_a_steady_one(
    slow_and_late: dict[str, list[Paper3DRepetition]],
) -> None:
    same, aligned, clock = (slow_and_late[name] for name in ("same", "aligned", "clock"))
    for rep in (1, 2):
        # The live estimate follows the hand (the person's spread in the prior): aligned or not, it leans on the
        # camera; on the clock it is fused against the model at the wrong place, and overconfident there.
        assert aligned[rep].report.rms_error_m <= 1.5 * same[rep].report.rms_error_m
        assert aligned[rep].report.rms_error_m < clock[rep].report.rms_error_m
        assert aligned[rep].report.nees_mean <= 6.0 < clock[rep].report.nees_mean
    # On the clock the slow repetition is cut at the model's duration and its goal learned off the end. (The
    # model of repetition 1 is its 8 s without the last 1.2 s of the minimum-jerk stroke: about 1 mm of motion,
    # a rest within the camera's noise, cut.)
    model_s = (len(same[0].record.covariances_m2) - 1) * Paper3DSettings().repetition.model.tick_s
    assert 6.5 < model_s < 8.0
    assert clock[1].t_s[-1] == pytest.approx(model_s)
    assert clock[1].goal_error_m > 0.02
    assert aligned[1].goal_error_m < 0.01


def test_a_slow_repetition_is_observed_to_its_end(slow_and_late: dict[str, list[Paper3DRepetition]]) -> None:
    slow = slow_and_late["aligned"][1]
    person = scheduled_repetitions(TablePath(), ((0.7, -0.3),), 0.3, np.random.default_rng(5))[1]
    assert slow.end_reason == "phase_end"
    # The data's end: the hand within end_radius_m of its goal from then on, not the model's duration. (Within
    # a second: the minimum-jerk stroke's last second moves a few millimetres, which its phase cannot place.)
    assert slow.motion_end_s == pytest.approx(motion_end_s(person, 0.003), abs=1.0)
    assert slow.t_s[-1] > 8.0 + 1.0
    assert np.all(np.diff(slow.phase_s) >= 0.0)
    assert slow.phase_s[-1] == pytest.approx((len(slow.record.covariances_m2) - 1) * 0.002, abs=0.3)  # the model's end


def test_under_matched_noise_the_aligned_estimate_is_consistent() -> None:
    """The camera draws from the noise model fusion assumes (40 px, 0.3 m): the first model is hardly
    better than the observations and a third of its ticks keep sigma0 along a ray, yet the aligned
    estimate stays consistent, NEES (expectation 3) between 1 and 6 at every repetition, like the clock's,
    instead of locking the phase at a wrong place (NEES 8-14 with each tick's own Q in the phase grid)."""
    settings = Paper3DSettings().matched_noise()
    assert settings.camera_noise.sigma_u_px == settings.repetition.camera_model.sigma_u_px == 40.0
    for rep in simulate_paper3d(3, "no_occlusion", settings, seed=0):
        assert 1.0 <= rep.report.nees_mean <= 6.0, rep.report
