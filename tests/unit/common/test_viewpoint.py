"""Active-perception gradient (exact, paper, planar, full) against finite differences; control law."""

from __future__ import annotations

import numpy as np
import pytest

from laif.common.covariance import CovarianceSettings, camera_covariance
from laif.common.geometry import look_at_rotation, rotation_2d, skew, so3_exp
from laif.common.reference import PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.viewpoint import (
    ViewpointSettings,
    pivot_twist,
    point_motion_gradient,
    rotation_gradient,
    saturate_twist,
    viewpoint_step,
)

H = 1e-5  # central differences: truncation ~H^2, rounding ~1e-16 / H, both << RTOL
RTOL = 1e-6

CAMERA = ZED2_HD720_PINHOLE


def random_spd(rng: np.random.Generator, dim: int, scale: float) -> np.ndarray:
    basis = np.linalg.qr(rng.normal(size=(dim, dim)))[0]
    return scale * basis @ np.diag(rng.uniform(0.1, 3.0, size=dim)) @ basis.T


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return so3_exp(rng.normal(size=3))


def reference_objective(Q: np.ndarray, sigma: np.ndarray, objective: str) -> float:
    """det / log det of (Q^-1 + Sigma^-1)^-1 straight from the definition."""
    det_p = np.linalg.det(np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(sigma)))
    return float(np.log(det_p) if objective == "logdet" else det_p)


def so3_central_difference(fun, rotation: np.ndarray) -> np.ndarray:
    return np.array([(fun(so3_exp(H * e) @ rotation) - fun(so3_exp(-H * e) @ rotation)) / (2 * H) for e in np.eye(3)])


def assert_close_vector(actual: np.ndarray, expected: np.ndarray) -> None:
    assert np.linalg.norm(actual - expected) <= RTOL * np.linalg.norm(expected), (actual, expected)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("objective", ["det", "logdet"])
def test_exact_gradient_matches_finite_differences(seed, objective):
    rng = np.random.default_rng(seed)
    Q, sigma_c, R = random_spd(rng, 3, 1e-3), random_spd(rng, 3, 1e-2), random_rotation(rng)
    value, g = rotation_gradient(Q, R @ sigma_c @ R.T, objective)
    assert value == pytest.approx(reference_objective(Q, R @ sigma_c @ R.T, objective), rel=1e-10)
    fd = so3_central_difference(lambda r: reference_objective(Q, r @ sigma_c @ r.T, objective), R)
    assert_close_vector(g, fd)


def paper_definition(Q: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Eqs. (10)-(11) term by term: det P tr(P^-1 (Q^-1 + Sigma^-1)^-2 Sigma^-2 dSigma_k)."""
    P = np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(sigma))
    sigma_inv = np.linalg.inv(sigma)
    grads = []
    for e in np.eye(3):
        d_sigma = skew(e) @ sigma - sigma @ skew(e)
        dP = P @ P @ sigma_inv @ sigma_inv @ d_sigma
        grads.append(np.linalg.det(P) * np.trace(np.linalg.inv(P) @ dP))
    return np.array(grads)


@pytest.mark.parametrize("seed", range(5))
def test_paper_form_matches_its_definition_but_not_the_exact_gradient(seed):
    rng = np.random.default_rng(100 + seed)
    Q, sigma_c, R = random_spd(rng, 3, 1e-3), random_spd(rng, 3, 1e-2), random_rotation(rng)
    sigma = R @ sigma_c @ R.T
    _, g_paper = rotation_gradient(Q, sigma, form="paper")
    assert_close_vector(g_paper, paper_definition(Q, sigma))
    _, g_exact = rotation_gradient(Q, sigma)
    assert np.linalg.norm(g_paper - g_exact) > 0.1 * np.linalg.norm(g_exact)


def test_paper_and_exact_agree_when_Q_and_sigma_commute():
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    Q = R @ np.diag([1.0, 4.0, 9.0]) @ R.T * 1e-3
    for permutation in ([0.5, 2.0, 30.0], [30.0, 0.5, 2.0]):
        sigma = R @ np.diag(permutation) @ R.T * 1e-3
        _, g_exact = rotation_gradient(Q, sigma)
        _, g_paper = rotation_gradient(Q, sigma, form="paper")
        det_p = reference_objective(Q, sigma, "det")
        # Aligned axes are stationary points of det P; both forms see that.
        assert np.linalg.norm(g_exact) <= 1e-9 * det_p and np.linalg.norm(g_paper) <= 1e-9 * det_p


@pytest.mark.parametrize("objective", ["det", "logdet"])
def test_planar_gradients(objective):
    rng = np.random.default_rng(4)
    Q = random_spd(rng, 2, 1e-2)
    sigma_c = np.diag([0.8**2, 0.03**2])
    theta = 0.9

    def objective_at(t: float) -> float:
        return reference_objective(Q, rotation_2d(t) @ sigma_c @ rotation_2d(t).T, objective)

    sigma = rotation_2d(theta) @ sigma_c @ rotation_2d(theta).T
    _, g = rotation_gradient(Q, sigma, objective)
    fd = (objective_at(theta + H) - objective_at(theta - H)) / (2 * H)
    assert np.ndim(g) == 0 and g == pytest.approx(fd, rel=RTOL)
    # Paper form in 2-D against its own definition.
    P = np.linalg.inv(np.linalg.inv(Q) + np.linalg.inv(sigma))
    generator = np.array([[0.0, -1.0], [1.0, 0.0]])
    d_sigma = generator @ sigma - sigma @ generator
    own = np.trace(P @ np.linalg.matrix_power(np.linalg.inv(sigma), 2) @ d_sigma)
    own *= np.linalg.det(P) if objective == "det" else 1.0
    _, g_paper = rotation_gradient(Q, sigma, objective, "paper")
    assert g_paper == pytest.approx(own, rel=1e-9)
    assert abs(g_paper - g) > 0.1 * abs(g)


def test_batched_gradient_equals_single():
    rng = np.random.default_rng(5)
    Q = np.stack([random_spd(rng, 3, 1e-3) for _ in range(4)])
    sigma = np.stack([random_spd(rng, 3, 1e-2) for _ in range(4)])
    values, grads = rotation_gradient(Q, sigma)
    assert values.shape == (4,) and grads.shape == (4, 3)
    for i in range(4):
        value, g = rotation_gradient(Q[i], sigma[i])
        assert value == pytest.approx(values[i], rel=1e-12) and np.allclose(g, grads[i], rtol=1e-12)


@pytest.mark.parametrize("model", ["ray", "diagonal"])
@pytest.mark.parametrize("objective", ["det", "logdet"])
def test_full_gradient_with_moving_point_matches_finite_differences(model, objective):
    rng = np.random.default_rng(6)
    cam = CovarianceSettings(model=model)
    pivot = np.array(PIVOT_M)
    point = np.array([0.35, 0.05, 0.03])
    position = np.array([0.45, 0.45, 0.55])
    R = so3_exp(0.15 * rng.normal(size=3)) @ look_at_rotation(position, pivot)
    Q = random_spd(rng, 3, 1e-3)
    occluded = model == "diagonal"

    def objective_of(delta: np.ndarray) -> float:
        # The camera turns about the pivot: orientation and position move together.
        r = so3_exp(delta) @ R
        p = pivot + so3_exp(delta) @ (position - pivot)
        sigma_c = camera_covariance(r.T @ (point - p), CAMERA, cam, occluded)
        return reference_objective(Q, r @ sigma_c @ r.T, objective)

    point_c = R.T @ (point - position)
    _, g_rot = rotation_gradient(Q, R @ camera_covariance(point_c, CAMERA, cam, occluded) @ R.T, objective)
    g = g_rot + point_motion_gradient(Q, R, point_c, point - pivot, CAMERA, cam, occluded, objective)
    fd = np.array([(objective_of(H * e) - objective_of(-H * e)) / (2 * H) for e in np.eye(3)])
    assert_close_vector(g, fd)
    step = viewpoint_step(
        Q, R, position, pivot, cam, point, occluded, ViewpointSettings(objective=objective, gradient="full"), CAMERA
    )
    assert_close_vector(step.gradient, fd)


def test_gradient_descent_reaches_remark_3_monotonically():
    rng = np.random.default_rng(7)
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    q_eig, s_eig = np.array([1.0, 4.0, 16.0]) * 1e-3, np.array([1.0, 3.0, 30.0]) * 1e-3
    Q = basis @ np.diag(q_eig) @ basis.T
    sigma_c = np.diag(s_eig)
    R = random_rotation(rng)
    dets = [reference_objective(Q, R @ sigma_c @ R.T, "det")]
    for _ in range(3000):
        _, g = rotation_gradient(Q, R @ sigma_c @ R.T, "logdet")
        R = so3_exp(-0.05 * g) @ R
        dets.append(reference_objective(Q, R @ sigma_c @ R.T, "det"))
    dets = np.array(dets)
    assert np.all(np.diff(dets) <= 1e-12 * dets[:-1])
    major_sigma = R[:, 2]  # sigma_c's largest eigenvalue is along the camera z axis
    minor_q = basis[:, 0]
    assert abs(major_sigma @ minor_q) > 0.99
    # Fiedler: the minimum over rotations pairs the eigenvalues in opposite order.
    optimum = np.prod(q_eig) * np.prod(s_eig) / np.prod(q_eig + s_eig[::-1])
    assert dets[-1] == pytest.approx(optimum, rel=1e-6)


def test_twist_rotates_about_the_pivot():
    g = np.array([0.3, -1.2, 0.5])
    position, pivot = np.array([0.5, 0.4, 0.6]), np.array(PIVOT_M)
    omega, v = pivot_twist(g, position, pivot, gain=2.0)
    assert np.allclose(omega, -2.0 * g)
    assert np.allclose(v, np.cross(omega, position - pivot))
    assert np.allclose(v, skew(pivot - position) @ omega)
    omega_2d, v_2d = pivot_twist(0.7, np.array([1.0, 2.0]), np.array([0.5, 0.5]), gain=3.0)
    assert omega_2d == pytest.approx(-2.1)
    assert v_2d @ np.array([0.5, 1.5]) == pytest.approx(0.0)
    assert np.allclose(v_2d, -2.1 * np.array([-1.5, 0.5]))


def test_saturation_caps_norms_and_keeps_direction():
    omega, v = np.array([3.0, -4.0, 0.0]), np.array([0.0, 0.6, 0.8])
    for max_w, max_v in [(1.0, 10.0), (10.0, 0.1), (2.0, 0.5)]:
        w_s, v_s = saturate_twist(omega, v, max_w, max_v)
        assert np.linalg.norm(w_s) <= max_w + 1e-12 and np.linalg.norm(v_s) <= max_v + 1e-12
        factor = np.linalg.norm(w_s) / np.linalg.norm(omega)
        assert np.allclose(w_s, factor * omega) and np.allclose(v_s, factor * v)
        assert np.isclose(np.linalg.norm(w_s), max_w) or np.isclose(np.linalg.norm(v_s), max_v)
    w_s, v_s = saturate_twist(omega, v, 100.0, 100.0)
    assert np.array_equal(w_s, omega) and np.array_equal(v_s, v)
    assert saturate_twist(4.0, np.array([0.0, 1.0]), 2.0, 10.0)[0] == pytest.approx(2.0)
    w0, v0 = saturate_twist(np.zeros(3), np.zeros(3), 1.0, 1.0)
    assert not w0.any() and not v0.any()


def test_viewpoint_step_3d_and_2d():
    rng = np.random.default_rng(8)
    cam = CovarianceSettings()
    pivot, position, point = np.array(PIVOT_M), np.array([0.3, 0.5, 0.6]), np.array([0.25, 0.1, 0.02])
    R = look_at_rotation(position, pivot)
    Q = random_spd(rng, 3, 1e-4)
    settings = ViewpointSettings(gain=1.0, objective="det", max_angular_rad_s=np.inf, max_linear_m_s=np.inf)
    step = viewpoint_step(Q, R, position, pivot, cam, point, occluded=True, settings=settings, intrinsics=CAMERA)
    sigma = R @ camera_covariance(R.T @ (point - position), CAMERA, cam, occluded=True) @ R.T
    det_p, g = rotation_gradient(Q, sigma)
    assert step.det_P == pytest.approx(float(det_p), rel=1e-12)
    assert np.allclose(step.gradient, g) and np.allclose(step.omega, -g)
    assert np.allclose(step.v, np.cross(step.omega, position - pivot))
    capped = viewpoint_step(Q, R, position, pivot, cam, point, settings=ViewpointSettings(gain=1e12), intrinsics=CAMERA)
    assert np.linalg.norm(capped.omega) <= 0.5 + 1e-12 and np.linalg.norm(capped.v) <= 0.25 + 1e-12

    sigma_c = np.diag([0.8**2, 0.03**2])
    Q2 = random_spd(rng, 2, 1e-2)
    theta = 0.4
    planar = viewpoint_step(Q2, rotation_2d(theta), np.array([1.0, 0.0]), np.zeros(2), sigma_c, settings=settings)
    _, dv = rotation_gradient(Q2, rotation_2d(theta) @ sigma_c @ rotation_2d(theta).T)
    assert planar.omega == pytest.approx(-dv) and np.allclose(planar.v, [0.0, -dv])
    log_step = viewpoint_step(
        Q2,
        rotation_2d(theta),
        np.array([1.0, 0.0]),
        np.zeros(2),
        sigma_c,
        settings=ViewpointSettings(objective="logdet"),
    )
    assert log_step.det_P == pytest.approx(planar.det_P, rel=1e-12)


def test_invalid_inputs_raise():
    cam = CovarianceSettings()
    with pytest.raises(ValueError, match="objective"):
        rotation_gradient(np.eye(3), np.eye(3), objective="trace")
    with pytest.raises(ValueError, match="form"):
        rotation_gradient(np.eye(3), np.eye(3), form="approx")
    with pytest.raises(ValueError, match="positive definite"):
        rotation_gradient(np.eye(3), -np.eye(3))
    with pytest.raises(ValueError, match="positive definite"):
        rotation_gradient(np.eye(3), -0.5 * np.eye(3))
    with pytest.raises(ValueError, match="Q must have shape"):
        rotation_gradient(np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="point_world"):
        viewpoint_step(np.eye(3), np.eye(3), np.zeros(3), np.ones(3), cam, intrinsics=CAMERA)
    with pytest.raises(ValueError, match="intrinsics"):
        viewpoint_step(np.eye(3), np.eye(3), np.zeros(3), np.ones(3), cam, point_world=np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="depth Z > 0"):
        viewpoint_step(
            np.eye(3),
            np.eye(3),
            np.zeros(3),
            np.ones(3),
            cam,
            point_world=np.array([0.0, 0.0, -1.0]),
            intrinsics=CAMERA,
        )
    with pytest.raises(ValueError, match="pinhole"):
        viewpoint_step(np.eye(2), np.eye(2), np.zeros(2), np.ones(2), np.eye(2), occluded=True)
    with pytest.raises(ValueError, match="gradient"):
        ViewpointSettings(gradient="approx")
    with pytest.raises(ValueError, match="gain"):
        pivot_twist(np.ones(3), np.zeros(3), np.ones(3), gain=-1.0)
    with pytest.raises(ValueError, match="speed limits"):
        saturate_twist(np.ones(3), np.ones(3), 0.0, 1.0)
