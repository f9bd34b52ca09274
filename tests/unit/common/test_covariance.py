"""Measurement covariance: Monte Carlo against the back-projection, frames, occlusion, missing depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from laif.common.covariance import (
    CovarianceSettings,
    back_project,
    camera_covariance,
    camera_covariance_derivative,
    depth_is_valid,
    information_from_covariance,
    measurement_information,
    project,
    rotate_covariance,
    viewing_ray,
)
from laif.common.geometry import rotation_2d, so3_exp
from laif.common.reference import ZED2_HD720_PINHOLE

SETTINGS = CovarianceSettings()  # paper values: 40 px, 0.3 m
CAMERA = ZED2_HD720_PINHOLE
N_SAMPLES = 200_000
# 5 standard errors per entry: with ~50 checked entries in this file the chance
# of a false failure is below 1e-4 (and the seeds are fixed anyway).
N_SE = 5.0

CENTRE = (CAMERA.cx_px, CAMERA.cy_px)
CORNER = (40.0, 30.0)
CASES = [(CENTRE, 0.5), (CENTRE, 2.5), (CORNER, 0.5), (CORNER, 2.5)]


def sample_points(pixel: tuple[float, float], depth: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Noisy back-projected samples and the nominal (mean) point."""
    rng = np.random.default_rng(seed)
    uv = np.asarray(pixel) + rng.normal(size=(N_SAMPLES, 2)) * [SETTINGS.sigma_u_px, SETTINGS.sigma_v_px]
    z = depth + SETTINGS.sigma_depth_m * rng.normal(size=N_SAMPLES)
    return back_project(uv, z, CAMERA), back_project(np.asarray(pixel), depth, CAMERA)


def sample_cov_and_se(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample covariance and the standard error of each entry (from the spread of the centred products)."""
    d = samples - samples.mean(axis=0)
    products = d[:, :, None] * d[:, None, :]
    return products.mean(axis=0), products.std(axis=0) / math.sqrt(len(samples))


@pytest.mark.parametrize(("pixel", "depth"), CASES)
def test_ray_model_matches_monte_carlo_every_entry(pixel, depth):
    samples, nominal = sample_points(pixel, depth, seed=1)
    cov_mc, se = sample_cov_and_se(samples)
    cov = camera_covariance(nominal, CAMERA, SETTINGS)
    assert np.all(np.abs(cov - cov_mc) <= N_SE * se), (cov, cov_mc, se)
    # Relative to sqrt(var_i var_j) the model is also accurate to ~1 %.
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    assert np.max(np.abs(cov - cov_mc) / scale) < 0.02


@pytest.mark.parametrize(("pixel", "depth"), CASES)
def test_diagonal_model_matches_monte_carlo_diagonal(pixel, depth):
    samples, nominal = sample_points(pixel, depth, seed=2)
    cov_mc, se = sample_cov_and_se(samples)
    cov = camera_covariance(nominal, CAMERA, CovarianceSettings(model="diagonal"))
    assert np.all(np.abs(np.diag(cov) - np.diag(cov_mc)) <= N_SE * np.diag(se))
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0


def test_diagonal_model_misses_the_corner_correlation():
    # Why "ray" is the default: off-centre the depth noise correlates X with Z strongly.
    samples, _ = sample_points(CORNER, 2.5, seed=3)
    assert abs(np.corrcoef(samples[:, 0], samples[:, 2])[0, 1]) > 0.5


def test_world_frame_covariance_matches_monte_carlo():
    rotation = so3_exp(np.array([0.4, -1.1, 0.7]))
    samples, nominal = sample_points(CORNER, 1.5, seed=4)
    world = samples @ rotation.T + np.array([0.3, -0.2, 0.5])
    cov_mc, se = sample_cov_and_se(world)
    cov = rotate_covariance(rotation, camera_covariance(nominal, CAMERA, SETTINGS))
    assert np.all(np.abs(cov - cov_mc) <= N_SE * se)


def test_rotate_covariance_batched_2d_and_3d():
    sigma_c = np.diag([0.8**2, 0.03**2])
    thetas = np.array([0.0, 0.3, -2.0])
    rotated = rotate_covariance(rotation_2d(thetas), sigma_c)
    assert rotated.shape == (3, 2, 2)
    for theta, cov in zip(thetas, rotated, strict=True):
        heading = np.array([np.cos(theta), np.sin(theta)])
        assert heading @ cov @ heading == pytest.approx(0.8**2)
    rotations = np.stack([so3_exp(v) for v in np.eye(3)])
    covs = rotate_covariance(rotations, np.diag([1.0, 2.0, 3.0]))
    assert np.allclose(np.linalg.eigvalsh(covs), [1.0, 2.0, 3.0])


def test_occlusion_scales_by_configured_factor():
    points = np.array([[0.1, -0.05, 0.8], [0.0, 0.0, 2.0]])
    plain = camera_covariance(points, CAMERA, SETTINGS)
    assert np.allclose(camera_covariance(points, CAMERA, SETTINGS, occluded=True), 2.0 * plain)
    mixed = camera_covariance(points, CAMERA, SETTINGS, occluded=np.array([True, False]))
    assert np.allclose(mixed, plain * np.array([2.0, 1.0])[:, None, None])
    tripled = camera_covariance(points, CAMERA, CovarianceSettings(occlusion_factor=3.0), occluded=True)
    assert np.allclose(tripled, 3 * plain)
    info = measurement_information(np.array([[300.0, 200.0]]), np.array([1.0]), CAMERA, SETTINGS, occluded=True)
    plain_info = measurement_information(np.array([[300.0, 200.0]]), np.array([1.0]), CAMERA, SETTINGS)
    assert np.allclose(info.information, plain_info.information / 2.0)


def test_valid_depth_information_is_inverse_covariance():
    pixels = np.array([[100.0, 650.0], [640.0, 360.0]])
    depth = np.array([0.6, 2.2])
    meas = measurement_information(pixels, depth, CAMERA, SETTINGS)
    assert meas.depth_valid.all()
    cov = camera_covariance(back_project(pixels, depth, CAMERA), CAMERA, SETTINGS)
    assert np.allclose(meas.information @ cov, np.eye(3), atol=1e-9)
    assert np.allclose(meas.point, back_project(pixels, depth, CAMERA))


@pytest.mark.parametrize("bad_depth", [np.nan, 0.0, np.inf, -1.0, 0.05, 50.0])
def test_missing_depth_gives_no_information_along_the_ray(bad_depth):
    pixels = np.array([[40.0, 700.0], [640.0, 360.0]])
    rotation = so3_exp(np.array([0.3, 0.2, -0.5]))
    meas = measurement_information(pixels, np.array([bad_depth, 1.0]), CAMERA, SETTINGS, camera_rotation=rotation)
    assert meas.depth_valid.tolist() == [False, True]
    info = meas.information[0]
    assert np.isfinite(info).all()
    ray_world = rotation @ viewing_ray(pixels[0], CAMERA)
    assert np.linalg.norm(info @ ray_world) <= 1e-12 * np.linalg.norm(info)
    eig = np.linalg.eigvalsh(info)
    assert eig[0] == pytest.approx(0.0, abs=1e-12 * eig[-1]) and eig[1] > 0.0
    # The point sits on the ray at the nominal depth.
    point_c = rotation.T @ meas.point[0]
    assert point_c[2] == pytest.approx(SETTINGS.nominal_depth_m)
    assert np.allclose(np.cross(point_c, viewing_ray(pixels[0], CAMERA)), 0.0, atol=1e-12)


def test_missing_depth_lateral_information_at_image_centre():
    meas = measurement_information(np.array(CENTRE), np.nan, CAMERA, SETTINGS, nominal_depth=2.0)
    expected = np.diag([(CAMERA.fx_px / (40.0 * 2.0)) ** 2, (CAMERA.fy_px / (40.0 * 2.0)) ** 2, 0.0])
    assert np.allclose(meas.information, expected)


def test_missing_depth_finite_ray_sigma_option():
    settings = CovarianceSettings(missing_depth_ray_sigma_m=1e3)
    meas = measurement_information(np.array([[200.0, 100.0]]), np.array([np.nan]), CAMERA, settings)
    ray = viewing_ray(np.array([200.0, 100.0]), CAMERA)
    assert np.allclose(meas.information[0] @ ray, ray / 1e6)
    assert np.all(np.linalg.eigvalsh(meas.information[0]) > 0.0)


def test_depth_validity():
    depth = np.array([np.nan, 0.0, -0.3, np.inf, 0.1, 0.2, 1.0, 20.0, 20.5])
    assert depth_is_valid(depth, SETTINGS).tolist() == [False] * 5 + [True] * 3 + [False]


def test_back_projection_round_trip_and_behind_camera():
    rng = np.random.default_rng(5)
    uv = rng.uniform([0, 0], [1280, 720], size=(50, 2))
    z = rng.uniform(0.3, 5.0, size=50)
    points = back_project(uv, z, CAMERA)
    assert np.allclose(project(points, CAMERA), uv)
    assert np.allclose(points[:, 2], z)
    assert np.isnan(project(np.array([0.1, 0.1, -1.0]), CAMERA)).all()
    ray = viewing_ray(uv, CAMERA)
    assert np.allclose(np.linalg.norm(ray, axis=-1), 1.0)
    assert np.allclose(np.cross(ray, points), 0.0, atol=1e-12)


@pytest.mark.parametrize("model", ["ray", "diagonal"])
def test_covariance_derivative_matches_finite_differences(model):
    settings = CovarianceSettings(model=model)
    point = np.array([-0.3, 0.2, 0.9])
    h = 1e-6
    fd = np.stack(
        [
            (camera_covariance(point + h * e, CAMERA, settings) - camera_covariance(point - h * e, CAMERA, settings))
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    assert np.allclose(
        camera_covariance_derivative(point, CAMERA, settings, occluded=True), 2.0 * fd, rtol=1e-6, atol=1e-12
    )


def test_information_from_covariance_is_symmetric_inverse():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(10, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    info = information_from_covariance(cov)
    assert np.array_equal(info, info.transpose(0, 2, 1))
    assert np.allclose(info @ cov, np.eye(3), atol=1e-9)
    with pytest.raises(ValueError, match="positive definite"):
        information_from_covariance(np.diag([1.0, -1.0, 1.0]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sigma_u_px": -1.0}, "sigma_u_px"),
        ({"sigma_depth_m": 0.0}, "sigma_depth_m"),
        ({"model": "full"}, "model"),
        ({"occlusion_factor": 0.5}, "occlusion_factor"),
        ({"depth_min_m": 2.0, "depth_max_m": 1.0}, "depth_max_m"),
        ({"missing_depth_ray_sigma_m": 0.0}, "missing_depth_ray_sigma_m"),
        ({"nominal_depth_m": math.nan}, "nominal_depth_m"),
    ],
)
def test_invalid_settings_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CovarianceSettings(**kwargs)


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="depth Z > 0"):
        camera_covariance(np.array([[0.0, 0.0, 1.0], [0.1, 0.0, -0.5]]), CAMERA, SETTINGS)
    with pytest.raises(ValueError, match="depth Z > 0"):
        camera_covariance(np.array([0.0, np.nan, 1.0]), CAMERA, SETTINGS)
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\)"):
        camera_covariance(np.zeros((4, 2)), CAMERA, SETTINGS)
    with pytest.raises(ValueError, match="pixels must be finite"):
        measurement_information(np.array([[np.nan, 3.0]]), np.array([1.0]), CAMERA, SETTINGS)
    with pytest.raises(ValueError, match="camera_rotation"):
        measurement_information(np.array([[1.0, 3.0]]), np.array([1.0]), CAMERA, SETTINGS, camera_rotation=np.eye(2))
    with pytest.raises(ValueError, match="nominal_depth"):
        measurement_information(np.array([[1.0, 3.0]]), np.array([np.nan]), CAMERA, SETTINGS, nominal_depth=-1.0)
    with pytest.raises(ValueError, match="covariance must have shape"):
        rotate_covariance(np.eye(4), np.eye(4))
