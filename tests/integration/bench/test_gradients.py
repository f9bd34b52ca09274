"""Which gradient steers the camera (``laif bench gradients``): every one beats the fixed camera; the rule.

The finite-difference checks of the gradients themselves are in tests/unit/common/test_viewpoint.py.
"""

from __future__ import annotations

import pytest

from laif.bench.cli import SUITES
from laif.bench.gradients import GRADIENTS, best_gradient, measure, step_us
from laif.common.viewpoint import ViewpointSettings
from laif.simulation.paper3d import Paper3DSettings


@pytest.fixture(scope="module")
def two_repetitions() -> dict[str, list[float]]:
    """paper3d without occlusion, seed 0, two repetitions, each gradient and the passive camera."""
    return measure((0,), 2, ("no_occlusion",))


@pytest.mark.parametrize("gradient", GRADIENTS)
def test_every_gradient_beats_the_passive_camera_on_repetition_2(two_repetitions, gradient) -> None:
    figures = two_repetitions
    # Measured: about 1/20 of the passive det P and 1/6 of its error.
    assert figures[f"mean_det_P_no_occlusion_{gradient}"][1] < 0.5 * figures["mean_det_P_no_occlusion_passive"][1]
    assert figures[f"rms_error_m_no_occlusion_{gradient}"][1] < 0.5 * figures["rms_error_m_no_occlusion_passive"][1]
    assert figures[f"rotation_rad_no_occlusion_{gradient}"][1] > 0.1


@pytest.mark.parametrize("gradient", ["exact", "paper"])
def test_rotation_gradients_do_not_turn_the_camera_on_the_isotropic_first_prior(two_repetitions, gradient) -> None:
    # Q = sigma0^2 I commutes with every Sigma: the gradient is zero and repetition 1 is the passive one.
    assert two_repetitions[f"rotation_rad_no_occlusion_{gradient}"][0] < 1e-6
    assert two_repetitions[f"mean_det_P_no_occlusion_{gradient}"][0] == pytest.approx(
        two_repetitions["mean_det_P_no_occlusion_passive"][0], rel=1e-6
    )


def figures_of(det: dict[str, list[float]], rms: dict[str, list[float]]) -> dict[str, list[float]]:
    return {**{f"mean_det_P_e_{g}": v for g, v in det.items()}, **{f"rms_error_m_e_{g}": v for g, v in rms.items()}}


def test_best_gradient_is_the_lowest_det_p_from_repetition_2_among_those_not_less_accurate() -> None:
    rms_ok = [0.05, 0.004, 0.004]
    # Repetition 1 does not count: "b" is best on repetitions 2-3 although its repetition 1 is the worst.
    figures = figures_of(
        {"a": [1.0, 3e-9, 1e-9], "b": [9.0, 2e-9, 1e-9], "c": [1.0, 5e-9, 1e-9]},
        {"a": rms_ok, "b": rms_ok, "c": rms_ok},
    )
    assert best_gradient(figures, ["e"], ["a", "b", "c"]) == ("b", ["b"])
    # "b" loses its place once its error is more than 5 % above the lowest.
    figures = figures_of({"a": [1.0, 3e-9, 1e-9], "b": [1.0, 2e-9, 1e-9]}, {"a": rms_ok, "b": [0.05, 0.0043, 0.0043]})
    assert best_gradient(figures, ["e"], ["a", "b"]) == ("a", ["a"])
    # Within 5 % of the best sum is a tie.
    figures = figures_of({"a": [1.0, 2.05e-9, 1e-9], "b": [1.0, 2e-9, 1e-9]}, {"a": rms_ok, "b": rms_ok})
    assert best_gradient(figures, ["e"], ["a", "b"]) == ("b", ["a", "b"])


def test_paper_option_keeps_eq_11_whatever_the_default() -> None:
    control = Paper3DSettings.paper().control
    assert (control.gradient, control.objective, control.gain) == ("paper", "det", 1e5)
    assert ViewpointSettings().gradient in GRADIENTS


def test_bench_suite_is_registered_and_times_every_gradient() -> None:
    assert SUITES["gradients"] == "laif.bench.gradients"
    timings = step_us(5)
    assert set(timings) == set(GRADIENTS) and all(len(t) == 5 and min(t) > 0 for t in timings.values())
