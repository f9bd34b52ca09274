"""Safety functions: each limit on its own, then the chained pipeline in closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from laif.common.geometry import so3_log
from laif.common.workspace import WORKSPACE_TOLERANCE_M, stall_speed, workspace_limit_twist
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.safety import (
    ACCELERATION_TOLERANCE,
    SafetyLimits,
    brake_command,
    camera_path_derivatives,
    capped_smallest_singular_value,
    clamp_joint_speed,
    damped_least_squares,
    joint_position_limit,
    limit_command,
    limit_joint_acceleration,
    outward_speed_limit,
    ramp_to_rest,
    singularity_damping,
    workspace_limit_joint_velocity,
)

# The shared CI cores are slow and noisy; correctness, not speed, is tested here.
settings.register_profile("safety", deadline=None, max_examples=100)
settings.load_profile("safety")

DT = 0.002
REP1 = np.array([0.0205, -1.4097, -2.2172, -1.0383, 2.2139, -1.2630])
BOX_LOWER = np.array([-0.85, -0.85, 0.0])
BOX_UPPER = np.array([0.85, 0.85, 1.0])

speeds = st.floats(-10.0, 10.0, allow_nan=False)
joint_vectors = st.lists(speeds, min_size=6, max_size=6).map(np.array)
positive = st.floats(0.05, 5.0)
limit_values = st.one_of(positive, st.lists(positive, min_size=6, max_size=6).map(np.array))


@pytest.fixture(scope="module")
def kin() -> UR5eKinematics:
    return UR5eKinematics()


def jacobian_with_singular_values(singular_values: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    v, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    return u @ np.diag(singular_values) @ v.T


def assert_parallel(a: np.ndarray, b: np.ndarray) -> None:
    """a = c b with c >= 0 (scale-free, so subnormal inputs are fine)."""
    scale = float(np.max(np.abs(b)))
    if scale == 0.0:
        np.testing.assert_array_equal(a, 0.0)
        return
    a, b = a / scale, b / scale
    c = float(a @ b) / float(b @ b)
    assert c >= 0.0
    np.testing.assert_allclose(a, c * b, atol=1e-12)


# --- damped least squares and damping schedule -------------------------------------------


def test_dls_without_damping_is_the_exact_inverse(kin: UR5eKinematics) -> None:
    rng = np.random.default_rng(1)
    checked = 0
    for q in rng.uniform(-np.pi, np.pi, size=(100, 6)):
        jac = kin.camera_jacobian(q)
        if np.linalg.svd(jac, compute_uv=False)[-1] < 0.1:
            continue
        twist = rng.normal(size=6)
        expected = np.linalg.solve(jac, twist)
        np.testing.assert_allclose(damped_least_squares(jac, twist, 0.0), expected, rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked > 20


@pytest.mark.parametrize("singular_values", [[2.0, 1.0, 0.5, 0.1, 0.01, 0.0], [1.0, 1.0, 0.3, 0.2, 1e-9, 1e-12]])
def test_dls_with_damping_is_the_regularised_normal_equation(singular_values: list[float]) -> None:
    jac = jacobian_with_singular_values(np.array(singular_values))
    twist = np.arange(1.0, 7.0)
    lam2 = 0.05**2
    expected = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), twist)
    np.testing.assert_allclose(damped_least_squares(jac, twist, lam2), expected, atol=1e-10)


def test_dls_of_a_non_finite_jacobian_ends_in_a_stop() -> None:
    jac = np.eye(6)
    jac[2, 4] = np.nan
    qdot = damped_least_squares(jac, np.ones(6), 0.01)
    assert not np.any(np.isfinite(qdot))
    np.testing.assert_array_equal(clamp_joint_speed(qdot, 1.0).value, 0.0)


@given(st.lists(st.floats(0.0, 3.0), min_size=6, max_size=6), st.floats(0.01, 1.0), st.integers(0, 2**32 - 1))
def test_capped_smallest_singular_value_is_min_of_svd_and_cap(
    singular_values: list[float], cap: float, seed: int
) -> None:
    jac = jacobian_with_singular_values(np.array(singular_values), seed)
    s = np.linalg.svd(jac, compute_uv=False)
    capped = capped_smallest_singular_value(jac, cap)
    assert 0.0 <= capped <= cap
    # Through the eigenvalues of J J^T: s^2 is exact to a few ulps of s_max^2 (so s itself to ~1e-8 at s = 0).
    assert abs(capped**2 - min(s[-1], cap) ** 2) <= 1e-13 * max(1.0, s[0] ** 2)


def test_damping_schedule() -> None:
    threshold, lam = 0.1, 0.2
    assert singularity_damping(0.12, threshold, lam) == 0.0
    assert singularity_damping(threshold, threshold, lam) == 0.0
    assert singularity_damping(0.0, threshold, lam) == pytest.approx(lam**2, abs=1e-15)
    assert singularity_damping(0.05, threshold, lam) == pytest.approx(0.75 * lam**2, rel=1e-12)


@given(st.floats(0.0, 0.2), st.floats(0.0, 0.2))
def test_damping_is_continuous_and_decreasing_in_the_smallest_singular_value(s1: float, s2: float) -> None:
    threshold, lam = 0.1, 0.1
    lo, hi = sorted((s1, s2))
    d_lo = singularity_damping(lo, threshold, lam)
    d_hi = singularity_damping(hi, threshold, lam)
    assert d_lo >= d_hi
    # Lipschitz with constant 2 lam^2 / threshold: no jump at the threshold.
    assert abs(d_lo - d_hi) <= 2 * lam**2 / threshold * (hi - lo) + 1e-15


@pytest.mark.parametrize("joint, name", [(4, "wrist (q5 = 0)"), (2, "elbow straight (q3 = 0)")])
def test_joint_speeds_stay_bounded_at_singularities(kin: UR5eKinematics, joint: int, name: str) -> None:
    threshold = lam = 0.1
    twist = np.array([0.05, -0.03, 0.02, 0.2, -0.1, 0.3])
    for offset in (1e-2, 1e-4, 1e-6, 0.0):
        q = REP1.copy()
        q[joint] = offset
        jac = kin.camera_jacobian(q)
        damping_sq = singularity_damping(capped_smallest_singular_value(jac, threshold), threshold, lam)
        assert damping_sq > 0.0, name
        qdot = damped_least_squares(jac, twist, damping_sq)
        # With lambda_max == threshold every direction has gain <= 1 / threshold.
        assert np.linalg.norm(qdot) <= np.linalg.norm(twist) / threshold * (1 + 1e-9), name
    exact = np.linalg.lstsq(kin.camera_jacobian(np.where(np.arange(6) == joint, 1e-6, REP1)), twist, rcond=None)[0]
    assert np.linalg.norm(exact) > 100 * np.linalg.norm(twist) / threshold, "the test configuration must be singular"


# --- joint speed ---------------------------------------------------------------------------


@given(joint_vectors, limit_values)
def test_clamp_never_exceeds_the_limit_and_keeps_direction(qdot: np.ndarray, limit) -> None:
    out, active = clamp_joint_speed(qdot, limit)
    assert np.all(np.abs(out) <= limit)
    assert_parallel(out, qdot)
    assert active == bool(np.any(np.abs(qdot) > limit))
    if not active:
        np.testing.assert_array_equal(out, qdot)
    else:
        # The leading joint ends exactly on its limit: no needless slowdown.
        assert np.max(np.abs(out) / limit) == pytest.approx(1.0, rel=1e-12)


def test_clamp_turns_a_non_finite_command_into_a_stop() -> None:
    out, active = clamp_joint_speed(np.array([0.1, np.nan, 0, 0, 0, 0]), 1.0)
    assert active
    np.testing.assert_array_equal(out, np.zeros(6))


# --- joint acceleration and the watchdog ramp -----------------------------------------------


@given(joint_vectors, joint_vectors, limit_values, st.sampled_from([0.002, 0.008, 0.1]))
def test_acceleration_limit_bounds_the_change_and_keeps_its_direction(
    cmd: np.ndarray, prev: np.ndarray, a_max, dt: float
) -> None:
    out, active = limit_joint_acceleration(cmd, prev, a_max, dt)
    step = np.asarray(a_max) * dt
    assert np.all(np.abs(out - prev) <= step * (1 + ACCELERATION_TOLERANCE) + 1e-15)
    assert_parallel(out - prev, cmd - prev)
    if not active:
        np.testing.assert_array_equal(out, cmd)
    else:
        assert np.max(np.abs(out - prev) / step) == pytest.approx(1.0, rel=ACCELERATION_TOLERANCE)


def ramp_steps(qdot: np.ndarray, a_max, dt: float) -> list[np.ndarray]:
    history = [qdot]
    while history[-1].any():
        history.append(ramp_to_rest(history[-1], a_max, dt))
        assert len(history) < 10_000
    return history


# Bounded so that a ramp is at most a few hundred cycles.
ramp_speeds = st.lists(st.floats(-np.pi, np.pi), min_size=6, max_size=6).map(np.array)
ramp_accelerations = st.one_of(st.floats(1.0, 5.0), st.lists(st.floats(1.0, 5.0), min_size=6, max_size=6).map(np.array))


@given(ramp_speeds, ramp_accelerations, st.sampled_from([0.008, 0.02]))
def test_ramp_to_rest_is_monotone_keeps_direction_and_ends_in_the_predicted_step(qdot: np.ndarray, a_max, dt) -> None:
    ratio = float(np.max(np.abs(qdot) / (np.asarray(a_max) * dt)))
    # Exact multiples are covered below; float rounding makes near-multiples ambiguous.
    assume(abs(ratio - round(ratio)) > 1e-6)
    history = ramp_steps(qdot, a_max, dt)
    assert len(history) - 1 == math.ceil(ratio)
    for before, after in zip(history, history[1:], strict=False):
        assert np.all(np.abs(after) <= np.abs(before))
        assert_parallel(after, qdot)
    np.testing.assert_array_equal(history[-1], np.zeros(6))


@pytest.mark.parametrize(
    "speed, a_max, dt, steps", [(0.3, 50.0, 0.002, 3), (1.0, 2.0, 0.002, 250), (np.pi, 1.0, 0.01, 315)]
)
def test_ramp_to_rest_with_exact_multiple_takes_exactly_that_many_steps(speed, a_max, dt, steps) -> None:
    qdot = np.array([speed, -0.5 * speed, 0.1 * speed, 0.0, -speed, 0.2 * speed])
    assert len(ramp_steps(qdot, a_max, dt)) - 1 == steps


# --- joint position limits -------------------------------------------------------------------

LOWER = np.full(6, -2 * np.pi)
UPPER = np.full(6, 2 * np.pi)
MARGIN = 0.05


@given(
    st.lists(st.floats(-2 * np.pi + MARGIN, 2 * np.pi - MARGIN), min_size=6, max_size=6).map(np.array),
    joint_vectors,
    st.one_of(st.none(), positive),
)
def test_joint_position_limit_keeps_the_next_position_inside(q: np.ndarray, qdot: np.ndarray, a_max) -> None:
    out, active = joint_position_limit(q, qdot, LOWER, UPPER, MARGIN, DT, a_max)
    nxt = q + out * DT
    assert np.all(nxt <= UPPER - MARGIN + 1e-12) and np.all(nxt >= LOWER + MARGIN - 1e-12)
    # Components are only shortened, never reversed or lengthened.
    assert np.all(out * qdot >= 0.0) and np.all(np.abs(out) <= np.abs(qdot))
    assert active == bool(np.any(out != qdot))
    if a_max is not None:
        distance = np.maximum(np.where(qdot > 0, UPPER - MARGIN - q, q - LOWER - MARGIN), 0.0)
        assert np.all(np.abs(out) <= np.sqrt(2 * a_max * distance) + 1e-12)


def test_joint_position_limit_at_and_beyond_the_limit_allows_only_motion_back() -> None:
    q = np.array([2 * np.pi - MARGIN, 2 * np.pi, 0.0, -2 * np.pi + MARGIN, -2 * np.pi - 0.1, 0.0])
    towards = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
    out, active = joint_position_limit(q, towards, LOWER, UPPER, MARGIN, DT)
    assert active
    np.testing.assert_array_equal(out, [0.0, 0.0, 1.0, 0.0, 0.0, -1.0])
    out, active = joint_position_limit(q, -towards, LOWER, UPPER, MARGIN, DT, 2.0)
    assert not active
    np.testing.assert_array_equal(out, -towards)


def test_accelerating_joint_brakes_before_its_limit() -> None:
    """Acceleration limit, then the braking-aware position limit, as in limit_command."""
    q, qdot = np.zeros(6), np.zeros(6)
    upper = np.full(6, 0.5 + MARGIN)
    for _ in range(2000):
        qdot = limit_joint_acceleration(np.full(6, np.pi), qdot, 2.0, DT).value
        qdot = joint_position_limit(q, qdot, -upper, upper, MARGIN, DT, 2.0).value
        q = q + qdot * DT
        assert np.all(q <= 0.5 + 1e-12)
    np.testing.assert_allclose(q, 0.5, atol=1e-6)
    np.testing.assert_allclose(qdot, 0.0, atol=1e-3)


# --- workspace ------------------------------------------------------------------------------------


def test_workspace_twist_below_min_height_stops_only_downward_motion() -> None:
    position = np.array([0.3, 0.1, 0.19])
    twist = np.array([0.1, -0.2, -0.05, 0.3, 0.2, 0.1])
    out, active = workspace_limit_twist(position, twist, 0.20, BOX_LOWER, BOX_UPPER)
    assert active
    np.testing.assert_array_equal(out, [0.1, -0.2, 0.0, 0.3, 0.2, 0.1])
    up = twist * np.array([1, 1, -1, 1, 1, 1])
    out, active = workspace_limit_twist(position, up, 0.20, BOX_LOWER, BOX_UPPER)
    assert not active
    np.testing.assert_array_equal(out, up)


def test_workspace_twist_outside_the_box_allows_only_motion_back() -> None:
    position = np.array([0.9, -0.9, 1.1])
    out, active = workspace_limit_twist(position, np.array([1.0, -1.0, 1.0, 0, 0, 0]), 0.2, BOX_LOWER, BOX_UPPER)
    assert active
    np.testing.assert_array_equal(out, np.zeros(6))
    back = np.array([-1.0, 1.0, -1.0, 0.5, 0, 0])
    out, active = workspace_limit_twist(position, back, 0.2, BOX_LOWER, BOX_UPPER)
    assert not active
    np.testing.assert_array_equal(out, back)


positions = st.lists(st.floats(-1.2, 1.2), min_size=3, max_size=3).map(np.array)
twists = st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6).map(np.array)


@given(positions, twists, st.one_of(st.none(), st.just(DT)))
def test_workspace_twist_never_moves_further_out(position: np.ndarray, twist: np.ndarray, dt) -> None:
    min_height = 0.2
    lower = np.array([BOX_LOWER[0], BOX_LOWER[1], min_height])
    out, active = workspace_limit_twist(position, twist, min_height, BOX_LOWER, BOX_UPPER, dt=dt)
    v = out[:3]
    np.testing.assert_array_equal(out[3:], twist[3:])
    assert np.all(v * twist[:3] >= 0.0) and np.all(np.abs(v) <= np.abs(twist[:3]))
    assert not np.any((position >= BOX_UPPER) & (v > 0)) and not np.any((position <= lower) & (v < 0))
    inside = np.all((position >= lower) & (position <= BOX_UPPER))
    if dt is not None and inside:
        nxt = position + v * dt
        assert np.all(nxt >= lower - 1e-12) and np.all(nxt <= BOX_UPPER + 1e-12)
    if dt is None and np.all((position > lower) & (position < BOX_UPPER)):
        assert not active


@given(positions, twists, st.floats(0.1, 2.0))
def test_workspace_twist_brakes_towards_a_face_and_returns_from_just_beyond_it(
    position: np.ndarray, twist: np.ndarray, brake: float
) -> None:
    lower = np.array([BOX_LOWER[0], BOX_LOWER[1], 0.2])
    out, _ = workspace_limit_twist(position, twist, 0.2, BOX_LOWER, BOX_UPPER, DT, brake)
    v = out[:3]
    np.testing.assert_array_equal(out[3:], twist[3:])
    room_up, room_down = BOX_UPPER - position, position - lower
    inside = (room_up >= 0) & (room_down >= 0)
    # Inside: never faster towards a face than the speed that still stops on it.
    assert np.all(~inside | (v <= np.sqrt(2 * brake * np.maximum(room_up, 0)) + 1e-12))
    assert np.all(~inside | (v >= -np.sqrt(2 * brake * np.maximum(room_down, 0)) - 1e-12))
    # Within the band beyond a face: back at least at the return speed; further out: never further out.
    below, above = -room_down, -room_up
    band_below = (below > 0) & (below <= WORKSPACE_TOLERANCE_M)
    band_above = (above > 0) & (above <= WORKSPACE_TOLERANCE_M)
    assert np.all(~band_below | (v >= np.sqrt(2 * brake * np.maximum(below, 0)) - 1e-12))
    assert np.all(~band_above | (v <= -np.sqrt(2 * brake * np.maximum(above, 0)) + 1e-12))
    assert np.all(~(below > 0) | (v >= 0)) and np.all(~(above > 0) | (v <= 0))


@given(positions, twists, st.floats(0.1, 2.0), st.floats(0.01, 0.3))
def test_workspace_twist_with_a_horizon_lets_a_stall_then_braking_end_within_the_band(
    position: np.ndarray, twist: np.ndarray, brake: float, horizon: float
) -> None:
    lower = np.array([BOX_LOWER[0], BOX_LOWER[1], 0.2])
    out, _ = workspace_limit_twist(position, twist, 0.2, BOX_LOWER, BOX_UPPER, DT, brake, horizon)
    v = out[:3]
    np.testing.assert_array_equal(out[3:], twist[3:])
    for outward, distance in ((v, BOX_UPPER - position), (-v, position - lower)):
        towards = np.maximum(outward, 0.0)
        reach = towards * horizon + towards**2 / (2 * brake)
        assert np.all((towards == 0) | (reach <= distance + WORKSPACE_TOLERANCE_M + 1e-12))
    # Beyond the band too, the camera is brought back.
    beyond = position < lower - WORKSPACE_TOLERANCE_M
    assert np.all(~beyond | (v >= np.sqrt(2 * brake * WORKSPACE_TOLERANCE_M) - 1e-12))


@given(st.floats(0.0, 0.05), st.floats(0.0, 0.05), st.floats(0.0, 1.0), st.floats(0.01, 0.3), st.floats(0.1, 2.0))
def test_outward_speed_limit_is_the_largest_speed_within_the_budget(
    budget: float, drift: float, drift_rate: float, horizon: float, brake: float
) -> None:
    def reach(w: float) -> float:
        return max(0.0, w * horizon + drift) + max(w + drift_rate, 0.0) ** 2 / (2 * brake)

    w = outward_speed_limit(budget, drift, drift_rate, horizon, brake)
    assert reach(w) <= budget * (1 + 1e-9) + 1e-15
    assert reach(w + 1e-6) > budget
    assert outward_speed_limit(budget, 0.0, 0.0, horizon, brake) == pytest.approx(
        stall_speed(budget, horizon, brake), rel=1e-12, abs=1e-15
    )


joint_configurations = st.lists(st.floats(-np.pi, np.pi), min_size=6, max_size=6).map(np.array)
joint_rates = st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6).map(np.array)


@given(joint_configurations, joint_rates)
def test_camera_path_derivatives_follow_the_kinematics_over_a_stall(q: np.ndarray, qdot: np.ndarray) -> None:
    kin = UR5eKinematics()
    state = kin.update(q)
    derivatives = camera_path_derivatives(state.jacobian, qdot)
    np.testing.assert_allclose(derivatives[0], state.jacobian[:3] @ qdot, atol=1e-12)
    spin = float(np.abs(qdot).sum())
    reach = float(np.linalg.norm(state.jacobian[:3], axis=0).max())
    for t in (0.02, 0.05, 0.1):
        taylor = state.position + sum(derivatives[k] * t ** (k + 1) / math.factorial(k + 1) for k in range(4))
        rest = reach * spin**5 * math.exp(spin * t) * t**5 / 120
        assert np.linalg.norm(kin.update(q + qdot * t).position - taylor) <= rest + 1e-12


def stall_path_heights(kin: UR5eKinematics, q: np.ndarray, qdot: np.ndarray, horizon: float) -> np.ndarray:
    """Camera z along the stall path ``q + qdot t``, t in [0, horizon]."""
    return np.array([kin.update(q + qdot * t).position[2] for t in np.linspace(0.0, horizon, 21)])


@given(joint_configurations, joint_rates, st.floats(-0.003, 0.005), st.floats(0.5, 2.0))
def test_workspace_prediction_keeps_a_stall_within_the_band_and_never_freezes(
    q: np.ndarray, qdot: np.ndarray, height_above: float, speed: float
) -> None:
    """Against the real kinematics: whatever the joint velocity, the path of a stall at the sent velocity stays
    above the band (from beyond it, no lower), and a velocity with a part along the floor still moves the camera."""
    kin = UR5eKinematics()
    qdot = qdot * speed
    state = kin.update(q)
    min_height = state.position[2] - height_above
    assume(0.0 < min_height < 0.9)
    horizon, brake = 0.1 + DT, 0.5
    out, active = workspace_limit_joint_velocity(
        state.position, state.jacobian, qdot, DT, min_height, BOX_LOWER, BOX_UPPER, horizon, brake
    )
    if not active:
        np.testing.assert_array_equal(out, qdot)
    floor = min(min_height - WORKSPACE_TOLERANCE_M, state.position[2])
    assert stall_path_heights(kin, q, out, horizon).min() >= floor - 1e-9
    # On or beyond the floor, never further down, however close to zero the component is.
    v = state.jacobian[:3] @ out
    assert height_above > 0.0 or v[2] >= 0.0
    along = np.linalg.norm((state.jacobian[:3] @ qdot)[:2])
    if along > 1e-3 and np.all(np.abs(state.position[:2]) < 0.8):
        assert np.linalg.norm(v) > 1e-6, "the arm froze at the floor"


def test_a_sideways_twist_moves_a_camera_that_a_stall_took_beyond_the_band(kin: UR5eKinematics) -> None:
    """Issue 12: 1.17 mm below the floor and still moving down (the arm going on at the last command), every
    twist, even one along the floor, gave zero motion."""
    start = kin.update(REP1)
    limits = SafetyLimits(min_camera_height_m=start.position[2] + 0.00117)
    down = damped_least_squares(start.jacobian, np.array([0.0, 0.0, -0.05, 0.0, 0.0, 0.0]), 0.0)
    for sideways in ([0.05, 0.0, 0.0], [0.0, -0.05, 0.01], [0.03, 0.03, -0.02]):
        q, qdot, lowest = REP1.copy(), down, start.position[2]
        for _ in range(100):
            state = kin.update(q)
            qdot = limit_command(
                limits, q, state.position, state.jacobian, np.array([*sideways, 0.0, 0.0, 0.0]), qdot, DT
            ).qdot
            v = state.jacobian[:3] @ qdot
            assert np.linalg.norm(v[:2]) > 1e-5, f"frozen at {state.position}"
            assert state.position[2] > limits.min_camera_height_m or v[2] >= 0.0, "further down from beyond the floor"
            q = q + qdot * DT
            lowest = min(lowest, kin.update(q).position[2])
        moved = kin.update(q).position - start.position
        assert moved[:2] @ np.array(sideways[:2]) > 0.2 * 0.05**2 * 100 * DT
        assert lowest >= start.position[2] - 1e-9


# --- limits object ----------------------------------------------------------------------------


def test_default_limits() -> None:
    limits = SafetyLimits()
    assert limits.joint_speed_rad_s == 1.0 and limits.min_camera_height_m == 0.20
    assert limits.joint_upper_rad == (2 * np.pi,) * 6
    hash(limits)
    with pytest.raises(ValidationError, match="frozen"):
        limits.joint_speed_rad_s = 2.0  # type: ignore[misc]


def test_sequences_are_stored_as_tuples() -> None:
    limits = SafetyLimits(workspace_lower_m=[-0.5, -0.5, 0.1], joint_lower_rad=np.full(6, -np.pi))
    assert limits.workspace_lower_m == (-0.5, -0.5, 0.1)
    assert isinstance(limits.joint_lower_rad, tuple)


@pytest.mark.parametrize(
    "field, value",
    [
        ("joint_speed_rad_s", 3.2),
        ("joint_speed_rad_s", 0.0),
        ("joint_speed_rad_s", float("nan")),
        ("joint_acceleration_rad_s2", -1.0),
        ("joint_position_margin_rad", -0.01),
        ("joint_lower_rad", (-7.0,) * 6),
        ("joint_upper_rad", (1.0,) * 5),
        ("joint_upper_rad", (-6.2,) * 6),
        ("workspace_lower_m", (0.0, 0.0)),
        ("workspace_upper_m", (0.85, -0.9, 1.0)),
        ("min_camera_height_m", 1.5),
        ("min_camera_height_m", -0.1),
        ("singular_value_threshold", 0.0),
        ("damping_max", -0.1),
        ("command_timeout_s", 0.0),
        ("command_timeout_s", float("inf")),
    ],
)
def test_invalid_limits_name_the_field(field: str, value) -> None:
    with pytest.raises(ValueError, match=field):
        SafetyLimits(**{field: value})


# --- the chained pipeline in closed loop ----------------------------------------------------------


def run_closed_loop(kin: UR5eKinematics, q: np.ndarray, twist: np.ndarray, steps: int, limits: SafetyLimits):
    qdot = np.zeros(6)
    for _ in range(steps):
        state = kin.update(q)
        command = limit_command(limits, q, state.position, state.jacobian, twist, qdot, DT)
        change = np.abs(command.qdot - qdot)
        if not {"joint_position", "workspace_prediction"} & set(command.active):
            assert np.all(change <= limits.joint_acceleration_rad_s2 * DT * (1 + ACCELERATION_TOLERANCE))
        assert np.all(np.abs(command.qdot) <= limits.joint_speed_rad_s)
        qdot = command.qdot
        q = q + qdot * DT
        yield kin.update(q), command


def test_pipeline_follows_a_safe_twist_exactly(kin: UR5eKinematics) -> None:
    twist = np.array([0.02, -0.01, 0.01, 0.05, 0.02, -0.05])
    state, command = list(run_closed_loop(kin, REP1.copy(), twist, 200, SafetyLimits()))[-1]
    assert command.active == () and command.damping_sq == 0.0
    np.testing.assert_allclose(state.jacobian @ command.qdot, twist, atol=1e-4)


def test_pipeline_keeps_the_camera_above_min_height(kin: UR5eKinematics) -> None:
    limits = SafetyLimits()
    twist = np.array([0.05, 0.02, -0.2, 0.3, -0.2, 0.1])  # dives towards the table while turning
    seen = set()
    for state, command in run_closed_loop(kin, REP1.copy(), twist, 500, limits):
        seen.update(command.active)
        # On the floor while turning, the camera may dip into the tolerance band, from where it is brought back.
        assert state.position[2] >= limits.min_camera_height_m - WORKSPACE_TOLERANCE_M
    assert "workspace" in seen
    assert state.position[2] == pytest.approx(limits.min_camera_height_m, abs=1e-3)


def test_pipeline_with_a_lagging_robot_stops_on_the_floor_and_keeps_moving_along_it(kin: UR5eKinematics) -> None:
    """The arm follows each command at speedJ's 10 rad/s^2 (as the sim backend): it overshot the floor by 4 mm,
    and a camera on the floor froze on any numerically downward component; braking and the tolerance band fix both."""
    limits = SafetyLimits()
    q, sent, actual = REP1.copy(), np.zeros(6), np.zeros(6)
    phases = [
        ("dive", np.array([0.05, 0.02, -0.4, 0, 0, 0]), 750),
        ("turn", np.array([0, 0, 0, 0.1, -0.2, 0.3]), 500),
        ("slide", np.array([0.05, -0.03, 0, 0, 0, 0]), 500),
    ]
    for name, twist, steps in phases:
        start = kin.update(q)
        for _ in range(steps):
            state = kin.update(q)
            sent = limit_command(limits, q, state.position, state.jacobian, twist, sent, DT).qdot
            assert state.position[2] >= limits.min_camera_height_m - 1e-4, name
            if name != "dive":
                assert sent.any(), f"{name}: the arm froze on the floor"
            new = limit_joint_acceleration(sent, actual, 10.0, DT).value
            q, actual = q + 0.5 * (actual + new) * DT, new
        end = kin.update(q)
        if name == "dive":
            assert end.position[2] == pytest.approx(limits.min_camera_height_m, abs=1e-4)
        elif name == "turn":
            turned = np.linalg.norm(so3_log(end.rotation @ start.rotation.T))
            assert turned > 0.5 * np.linalg.norm(twist[3:]) * steps * DT
        else:
            np.testing.assert_allclose((end.position - start.position)[:2], twist[:2] * steps * DT, rtol=0.1)


def test_pipeline_through_the_wrist_singularity_stays_bounded(kin: UR5eKinematics) -> None:
    q = REP1.copy()
    q[4] = 0.02  # near q5 = 0
    twist = np.array([0.0, 0.0, 0.0, 0.4, 0.0, 0.0])
    seen = set()
    for _state, command in run_closed_loop(kin, q, twist, 300, SafetyLimits()):
        seen.update(command.active)
    assert "singularity" in seen


def test_brake_keeps_a_resting_arm_at_rest_and_ramps_a_moving_one_away_from_the_faces(kin: UR5eKinematics) -> None:
    limits = SafetyLimits()
    state = kin.update(REP1)
    rest = brake_command(limits, REP1, state.position, state.jacobian, np.zeros(6), DT)
    assert not np.any(rest.qdot) and rest.active == ()
    moving = np.array([0.3, -0.2, 0.1, 0.0, 0.2, -0.1])
    braked = brake_command(limits, REP1, state.position, state.jacobian, moving, DT)
    # The camera is well inside the workspace here: the brake is the plain ramp.
    np.testing.assert_allclose(braked.qdot, ramp_to_rest(moving, limits.joint_acceleration_rad_s2, DT), atol=1e-12)
    qdot, cycles = moving, 0
    while np.any(qdot) and cycles < 1000:
        qdot = brake_command(limits, REP1, state.position, state.jacobian, qdot, DT).qdot
        cycles += 1
    assert not np.any(qdot), "the brake never reached rest"
    assert cycles <= math.ceil(np.abs(moving).max() / limits.joint_acceleration_rad_s2 / DT) + 1
