"""DMP: reproduction accuracy, loop-free rollout against numerical integration, records, validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from laif.common.dmp import (
    DMP,
    DMPConfig,
    basis,
    fit_residual,
    gate,
    phase,
    rollout_linear_system,
)

T = 8.0
DT = 0.002
TIMES = np.arange(4001) * DT  # 8 s at 2 ms


def _rest_to_rest(t: np.ndarray) -> np.ndarray:
    """Quintic time warp 0 -> 1 with zero velocity and acceleration at both ends."""
    s = np.clip(t / T, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)


def fingertip_path(t: np.ndarray) -> np.ndarray:
    """An open fingertip-like path on a table near the pivot (0.27, 0.15, 0), metres, (N, 3)."""
    w = _rest_to_rest(t)
    return np.stack(
        [
            0.27 + 0.10 * np.sin(2.5 * w) + 0.02 * np.sin(7.0 * w),
            0.15 + 0.08 * np.sin(1.7 * w + 0.3),
            0.005 + 0.02 * w + 0.04 * w * (1.0 - w) * np.cos(3.0 * w),
        ],
        axis=1,
    )


def closed_loop(t: np.ndarray) -> np.ndarray:
    """A figure-of-eight that ends exactly where it starts on every axis, (N, 3)."""
    th = 2.0 * np.pi * _rest_to_rest(t)
    return np.stack(
        [0.27 + 0.10 * np.sin(th), 0.15 + 0.08 * np.sin(2.0 * th), 0.01 * (1.0 - np.cos(th))],
        axis=1,
    )


def rms(error: np.ndarray) -> float:
    """RMS of the Euclidean error over samples, (N, D) -> scalar."""
    return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))


# --- reproduction accuracy ---------------------------------------------------


@pytest.mark.parametrize("config", [DMPConfig(), DMPConfig(objective="position")], ids=["forcing", "position"])
def test_open_curve_is_reproduced_sub_mm(config: DMPConfig) -> None:
    Y = fingertip_path(TIMES)
    model = DMP.fit(TIMES, Y, config)
    assert rms(model.rollout(TIMES) - Y) <= 0.5e-3
    np.testing.assert_array_equal(model.y0, Y[0])
    np.testing.assert_array_equal(model.goal, Y[-1])
    assert model.duration == pytest.approx(T)
    assert model.weights.shape == (3, 100)


@pytest.mark.parametrize("scaling", ["none", "goal"])
def test_closed_loop_is_reproduced_without_blow_up(scaling: str) -> None:
    Y = closed_loop(TIMES)
    # The reference's (g - y0) scale would be ~1e-9 here: weights of order 1e10.
    Y[-1] += 1e-9
    model = DMP.fit(TIMES, Y, DMPConfig(scaling=scaling))
    assert np.all(np.isfinite(model.weights))
    assert np.abs(model.weights).max() < 1e3
    assert rms(model.rollout(TIMES) - Y) <= 0.5e-3


def test_goal_scaling_open_curve_and_new_goal() -> None:
    Y = fingertip_path(TIMES)
    model = DMP.fit(TIMES, Y, DMPConfig(scaling="goal"))
    assert rms(model.rollout(TIMES) - Y) <= 0.5e-3
    # Doubling g - y0 on every axis doubles the trajectory about y0 (all |g - y0| > threshold).
    assert np.all(np.abs(model.goal - model.y0) > model.config.goal_threshold_m)
    goal = model.y0 + 2.0 * (model.goal - model.y0)
    stretched = model.rollout(TIMES, goal=goal)
    np.testing.assert_allclose(stretched - model.y0, 2.0 * (model.rollout(TIMES) - model.y0), atol=1e-12)


def test_two_dimensional_curve_uses_the_same_code() -> None:
    Y = fingertip_path(TIMES)[:, :2]
    model, residual = fit_residual(TIMES, Y)
    assert model.dim == 2 and model.weights.shape == (2, 100)
    assert residual.shape == Y.shape
    assert rms(residual) <= 0.5e-3


def test_exponential_phase_accuracy() -> None:
    # Measured: 0.6 um (open) and 7 um (closed loop) RMS with alpha_x = 4.6.
    for path in (fingertip_path, closed_loop):
        Y = path(TIMES)
        model = DMP.fit(TIMES, Y, DMPConfig(phase="exponential"))
        assert rms(model.rollout(TIMES) - Y) <= 0.05e-3


def test_position_objective_is_robust_to_noise() -> None:
    Y = fingertip_path(TIMES)
    noisy = Y + np.random.default_rng(3).normal(0.0, 0.5e-3, Y.shape)
    model = DMP.fit(TIMES, noisy, DMPConfig(objective="position"))
    # Measured about 0.15 mm against the noise-free path (0.5 mm white noise).
    assert rms(model.rollout(TIMES) - Y) <= 0.5e-3


def test_gradient_derivatives_accept_non_uniform_times() -> None:
    t = TIMES + np.random.default_rng(4).uniform(-0.4, 0.4, TIMES.size) * DT
    t[0], t[-1] = 0.0, T
    Y = fingertip_path(t)
    with pytest.raises(ValueError, match="uniform"):
        DMP.fit(t, Y)
    model, residual = fit_residual(t, Y, DMPConfig(derivative="gradient"))
    assert rms(residual) <= 0.5e-3
    np.testing.assert_allclose(residual, model.rollout(t) - Y, atol=0.0)


def test_fit_is_deterministic() -> None:
    Y = fingertip_path(TIMES)
    first, second = DMP.fit(TIMES, Y), DMP.fit(TIMES, Y.copy())
    assert first.weights.tobytes() == second.weights.tobytes()


def test_fit_residual_is_rollout_minus_data_at_any_time_origin() -> None:
    Y = fingertip_path(TIMES)
    model, residual = fit_residual(TIMES + 100.0, Y)
    np.testing.assert_allclose(residual, model.rollout(TIMES) - Y, rtol=0.0, atol=1e-12)
    assert model.duration == pytest.approx(T)


# --- loop-free rollout against numerical integration --------------------------


def _reference_rollout(model: DMP, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """solve_ivp on the continuous ODE, forcing evaluated at the solver's own times."""
    c, dim = model.config, model.dim
    tau, g = model.duration, model.goal

    def rhs(time: float, state: np.ndarray) -> np.ndarray:
        now = np.array([time])
        forcing = gate(now, tau, c)[0] * (basis(phase(now, tau, c), c) @ model.weights.T)[0]
        y, z = state[:dim], state[dim:]
        return np.concatenate([z / tau, (c.alpha * (c.beta * (g - y) - z) + forcing) / tau])

    sol = solve_ivp(
        rhs,
        (0.0, t[-1]),
        np.concatenate([model.y0, np.zeros(dim)]),
        method="DOP853",
        rtol=1e-12,
        atol=1e-14,
        t_eval=t,
    )
    assert sol.success
    return sol.y[:dim].T, sol.y[dim:].T / tau


@pytest.mark.parametrize(
    ("config", "duration", "pos_tol", "vel_tol"),
    [
        # First-order hold on a step of at most T / (40 (M - 1)); the error is O(step^2).
        # Measured: 0.9 um / 7 um/s (default), 3-11 um / 70-110 um/s (T = 2 s, M = 30),
        # for weights ~50 and ranges of about 0.3 m.
        (DMPConfig(), 8.0, 2e-6, 2e-5),
        (DMPConfig(n_kernels=30, beta=5.0), 2.0, 2e-5, 3e-4),  # critically damped: beta = alpha / 4
        (DMPConfig(n_kernels=30, phase="exponential"), 2.0, 2e-5, 3e-4),
    ],
    ids=["default", "critical", "exponential"],
)
def test_rollout_matches_numerical_integration(
    config: DMPConfig, duration: float, pos_tol: float, vel_tol: float
) -> None:
    rng = np.random.default_rng(1)
    weights = rng.normal(0.0, 50.0, (2, config.n_kernels))
    model = DMP(config, np.array([0.1, -0.2]), np.array([0.3, 0.0]), duration, weights)
    t = np.linspace(0.0, 1.5 * duration, 61)  # also past T
    ref_y, ref_v = _reference_rollout(model, t)
    y, v = model.rollout_with_velocity(t)
    assert np.abs(y - ref_y).max() <= pos_tol
    assert np.abs(v - ref_v).max() <= vel_tol


def test_rollout_error_is_second_order_in_the_step() -> None:
    config = DMPConfig(n_kernels=30)
    weights = np.random.default_rng(2).normal(0.0, 50.0, (2, 30))
    model = DMP(config, np.array([0.1, -0.2]), np.array([0.3, 0.0]), 2.0, weights)
    coarse = np.linspace(0.0, 3.0, 31)
    ref, _ = _reference_rollout(model, coarse)
    errors = []
    for step in (1 / 600, 1 / 1200):
        t = np.arange(round(3.0 / step) + 1) * step
        errors.append(np.abs(model.rollout(t)[:: round(0.1 / step)] - ref).max())
    assert 3.5 < errors[0] / errors[1] < 4.5


@pytest.mark.parametrize("beta", [0.8, 5.0, 30.0], ids=["overdamped", "critical", "underdamped"])
def test_linear_system_is_exact_for_piecewise_linear_input(beta: float) -> None:
    """The discretisation claim itself: exact for an input linear between samples."""
    rng = np.random.default_rng(5)
    dt, n, alpha, tau = 0.05, 41, 20.0, 1.5
    u = rng.normal(0.0, 30.0, (n, 2))
    y0, goal, v0 = np.array([0.2, -0.1]), np.array([-0.3, 0.4]), np.array([0.5, 0.0])
    y, v = rollout_linear_system(u, dt, y0, goal, v0, alpha, beta, tau)
    state = np.concatenate([y0, tau * v0])
    ref = [state[:2]]
    for k in range(n - 1):  # integrate each interval separately: the input is smooth there

        def rhs(s: float, x: np.ndarray, k: int = k) -> np.ndarray:
            inp = u[k] + (u[k + 1] - u[k]) * s / dt
            return np.concatenate([x[2:] / tau, (alpha * (beta * (goal - x[:2]) - x[2:]) + inp) / tau])

        state = solve_ivp(rhs, (0.0, dt), state, method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]
        ref.append(state[:2])
    np.testing.assert_allclose(y, np.array(ref), rtol=0.0, atol=1e-11)
    np.testing.assert_allclose(v[-1], state[2:] / tau, rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(y[0], y0, rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(v[0], v0, rtol=0.0, atol=1e-15)


def test_non_uniform_and_coarse_times_match_the_fine_rollout() -> None:
    model = DMP.fit(TIMES, fingertip_path(TIMES))
    fine, fine_v = model.rollout_with_velocity(TIMES)
    sub = np.sort(np.random.default_rng(6).choice(TIMES.size, 300, replace=False))
    np.testing.assert_allclose(model.rollout(TIMES[sub]), fine[sub], rtol=0.0, atol=2e-9)
    coarse = TIMES[::200]  # uniform from 0 but 0.4 s apart
    y, v = model.rollout_with_velocity(coarse)
    np.testing.assert_allclose(y, fine[::200], rtol=0.0, atol=2e-9)
    np.testing.assert_allclose(v, fine_v[::200], rtol=0.0, atol=1e-8)


def test_velocity_output_is_the_derivative_of_position() -> None:
    model = DMP.fit(TIMES, fingertip_path(TIMES))
    y, v = model.rollout_with_velocity(TIMES, v0=np.array([0.01, -0.02, 0.0]))
    np.testing.assert_allclose(v[0], [0.01, -0.02, 0.0], rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(np.gradient(y, DT, axis=0)[1:-1], v[1:-1], rtol=0.0, atol=1e-5)


# --- convergence to the goal ------------------------------------------------------


def test_linear_model_converges_to_goal() -> None:
    y0, goal = np.array([0.3, 0.1, 0.02]), np.array([0.2, 0.25, 0.0])
    model = DMP.linear(y0, goal, T)
    assert not model.weights.any()
    t = np.linspace(0.0, 40.0 * T, 401)
    y = model.rollout(t)
    np.testing.assert_allclose(y[0], y0, rtol=0.0, atol=1e-15)
    distance = np.linalg.norm(y - goal, axis=1)
    assert np.all(np.diff(distance) <= 1e-15)  # overdamped from rest: monotone
    assert distance[-1] <= 1e-12


def test_trained_model_settles_at_goal_after_T() -> None:
    model = DMP.fit(TIMES, fingertip_path(TIMES))
    assert gate(np.array([T, 1.5 * T]), T, model.config).tolist() == [0.0, 0.0]
    t = np.linspace(0.0, 40.0 * T, 801)
    y = model.rollout(t)
    after = np.linalg.norm(y[t >= 2 * T] - model.goal, axis=1)
    assert after[0] <= 1e-3 and after[-1] <= 1e-12


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_scale_none_translates_exactly(offset: list[float]) -> None:
    model = DMP.fit(TIMES[:501], fingertip_path(TIMES[:501] * 8.0))
    d = np.array(offset)
    shifted = model.rollout(TIMES[:501], y0=model.y0 + d, goal=model.goal + d)
    np.testing.assert_allclose(shifted, model.rollout(TIMES[:501]) + d, rtol=0.0, atol=1e-12)


# --- phase, gate, basis -------------------------------------------------------------


def test_phase_gate_and_basis_shapes_and_values() -> None:
    config = DMPConfig(n_kernels=10)
    t = np.array([0.0, 2.0, 7.6, 8.0, 12.0])
    np.testing.assert_allclose(phase(t, T, config), [0.0, 0.25, 0.95, 1.0, 1.0])
    np.testing.assert_allclose(phase(t, T, DMPConfig(phase="exponential", alpha_x=2.0)), np.exp(-2.0 * t / T))
    np.testing.assert_allclose(gate(t, T, config), [1.0, 1.0, 1.0, 0.0, 0.0])
    # 1 - smoothstep5(u), u = (t/T - 0.95) / 0.05: 0.5 at u = 1/2, 1 - 0.103515625 at u = 1/4.
    np.testing.assert_allclose(gate(np.array([7.7, 7.8]), T, config), [0.896484375, 0.5], rtol=1e-12)
    b = basis(np.linspace(0.0, 1.0, 7), config)
    assert b.shape == (7, 10)
    np.testing.assert_allclose(b.sum(axis=1), 1.0)
    assert np.argmax(b[0]) == 0 and np.argmax(b[-1]) == 9
    assert np.all(np.isfinite(basis(np.array([0.0, 1e-9]), DMPConfig(phase="exponential"))))


# --- records ----------------------------------------------------------------------


def test_record_round_trips_bit_exactly() -> None:
    model = DMP.fit(TIMES, fingertip_path(TIMES), DMPConfig(scaling="goal", phase="exponential"))
    text = json.dumps(model.to_record())
    back = DMP.from_record(json.loads(text))
    assert back.config == model.config
    assert back.weights.tobytes() == model.weights.tobytes()
    assert back.y0.tobytes() == model.y0.tobytes() and back.goal.tobytes() == model.goal.tobytes()
    assert back.duration == model.duration
    assert back.rollout(TIMES).tobytes() == model.rollout(TIMES).tobytes()
    assert json.dumps(back.to_record()) == text


def test_a_version_1_record_loads_its_goal_threshold_under_the_new_name() -> None:
    model = DMP.fit(TIMES, fingertip_path(TIMES), DMPConfig(scaling="goal", goal_threshold_m=0.02))
    record = json.loads(json.dumps(model.to_record()))
    record["version"] = 1
    record["config"]["goal_threshold"] = record["config"].pop("goal_threshold_m")
    back = DMP.from_record(record)
    assert back.config == model.config
    assert back.rollout(TIMES).tobytes() == model.rollout(TIMES).tobytes()


def _record() -> dict:
    return json.loads(json.dumps(DMP.fit(TIMES[:1001], closed_loop(TIMES[:1001] * 4.0)).to_record()))


@pytest.mark.parametrize(
    ("field", "mutate"),
    [
        ("version", lambda r: r.update(version=3)),
        ("version", lambda r: r.update(version=True)),
        ("version", lambda r: r.update(version=1.0)),
        ("schema", lambda r: r.update(schema="pickle")),
        ("weights", lambda r: r.update(weights=r["weights"][:2])),
        ("weights", lambda r: r["weights"][0].pop()),
        ("weights", lambda r: r["weights"][1].__setitem__(3, math.nan)),
        ("weights", lambda r: r.update(weights="zeros")),
        ("goal", lambda r: r.update(goal=r["goal"][:2])),
        ("y0", lambda r: r["y0"].__setitem__(0, math.inf)),
        ("duration", lambda r: r.update(duration=-1.0)),
        ("duration", lambda r: r.update(duration=math.nan)),
        ("n_kernels", lambda r: r["config"].update(n_kernels=50)),
        ("alpha", lambda r: r["config"].update(alpha="20")),
        ("config", lambda r: r["config"].pop("ridge")),
        ("record fields", lambda r: r.update(extra=1)),
    ],
)
def test_record_rejects_bad_fields(field: str, mutate) -> None:
    record = _record()
    mutate(record)
    with pytest.raises(ValueError, match=field if field != "n_kernels" else "weights"):
        DMP.from_record(json.loads(json.dumps(record)))


# --- validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("alpha", 0.0),
        ("alpha", math.inf),
        ("beta", -1.0),
        ("n_kernels", 1),
        ("n_kernels", True),
        ("phase", "log"),
        ("alpha_x", math.nan),
        ("gate_width", 0.0),
        ("gate_width", 1.5),
        ("scaling", "start"),
        ("goal_threshold_m", -1e-3),
        ("objective", "velocity"),
        ("derivative", "spline"),
        ("savgol_window", 20),
        ("savgol_window", 3),
        ("ridge", 0.0),
    ],
)
def test_config_validation_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"(?s){field}.*{value!r}"):
        DMPConfig(**{field: value})


def test_bad_inputs_are_rejected() -> None:
    Y = fingertip_path(TIMES)
    with pytest.raises(ValueError, match="strictly increasing"):
        DMP.fit(TIMES[::-1], Y)
    with pytest.raises(ValueError, match="shape"):
        DMP.fit(TIMES, Y[:-1])
    with pytest.raises(ValueError, match="finite"):
        DMP.fit(TIMES, np.where(TIMES[:, None] > 4.0, np.nan, Y))
    model = DMP.fit(TIMES, Y)
    with pytest.raises(ValueError, match=">= 0"):
        model.rollout(TIMES - 1.0)
    with pytest.raises(ValueError, match="goal"):
        model.rollout(TIMES, goal=np.zeros(2))
    with pytest.raises(ValueError, match="weights"):
        DMP(model.config, model.y0, model.goal, T, model.weights[:, :-1])
    with pytest.raises(AttributeError):
        model.duration = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        model.weights[0, 0] = 1.0
