"""``laif bench core``: speed and accuracy of the LAIF maths (DMP, fusion, viewpoint, covariance model)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from laif.common.covariance import CovarianceSettings, back_project, camera_covariance, measurement_information
from laif.common.dmp import DMP, DMPConfig
from laif.common.fusion import fuse_batch
from laif.common.geometry import look_at_rotation
from laif.common.reference import PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.scene import TablePath
from laif.common.viewpoint import ViewpointSettings, viewpoint_step


def median_ms(action: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``action`` in milliseconds (after one warm-up call)."""
    action()
    timings = []
    for _ in range(repeats):
        start = time.perf_counter()
        action()
        timings.append(time.perf_counter() - start)
    return statistics.median(timings) * 1e3


def benchmark_curve() -> tuple[np.ndarray, np.ndarray]:
    """The demo's 8 s fingertip path sampled at 2 ms: t (4001,), Y (4001, 3)."""
    t = np.linspace(0.0, 8.0, 4001)
    return t, TablePath().position(t)


def dmp_figures(repeats: int) -> dict[str, float]:
    t, Y = benchmark_curve()
    config = DMPConfig()
    model = DMP.fit(t, Y, config)
    error = model.rollout(t) - Y
    return {
        "dmp_train_ms": median_ms(lambda: DMP.fit(t, Y, config), repeats),
        "dmp_rollout_ms": median_ms(lambda: model.rollout(t), repeats),
        "dmp_rollout_rms_mm": float(np.sqrt(np.mean(np.sum(error**2, axis=1)))) * 1e3,
    }


def fusion_us_per_tick(repeats: int, ticks: int = 10_000) -> float:
    """One repetition of fusion (one camera, 90 % of ticks observed), batched."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(ticks, 3, 3)) * 0.01
    Q = a @ np.swapaxes(a, -1, -2) + 1e-6 * np.eye(3)
    b = rng.normal(size=(ticks, 1, 3, 3)) * 0.02
    information = np.linalg.inv(b @ np.swapaxes(b, -1, -2) + 1e-6 * np.eye(3))
    x1 = rng.normal(size=(ticks, 3))
    points = x1[:, None, :] + rng.normal(size=(ticks, 1, 3)) * 0.01
    valid = rng.random((ticks, 1)) < 0.9
    return median_ms(lambda: fuse_batch(x1, Q, points, information, valid), repeats) * 1e3 / ticks


def viewpoint_step_us(repeats: int) -> float:
    """One control tick: Sigma from the pinhole model, P, the exact gradient and the saturated twist."""
    pivot = np.asarray(PIVOT_M)
    position = pivot + np.array([-0.3, -0.2, 0.4])
    rotation = look_at_rotation(position, pivot)
    camera = CovarianceSettings()
    Q = np.diag([4e-4, 1e-4, 2.5e-3])
    point = pivot + np.array([0.05, -0.02, 0.01])
    control = ViewpointSettings()
    calls = 200
    per_batch = median_ms(
        lambda: [
            viewpoint_step(Q, rotation, position, pivot, camera, point, False, control, ZED2_HD720_PINHOLE)
            for _ in range(calls)
        ],
        max(3, repeats // 5),
    )
    return per_batch * 1e3 / calls


def covariance_mc_max_rel_err(samples: int = 200_000) -> float:
    """Largest error of the "ray" covariance against Monte Carlo, over the image centre and a corner, near and far.

    Entries are compared relative to ``sqrt(var_i var_j)`` so that near-zero
    off-diagonals do not divide by zero.
    """
    settings = CovarianceSettings()
    f = ZED2_HD720_PINHOLE
    rng = np.random.default_rng(0)
    worst = 0.0
    for pixel in ((f.cx_px, f.cy_px), (40.0, 30.0)):
        for depth in (0.5, 2.5):
            u = pixel[0] + settings.sigma_u_px * rng.standard_normal(samples)
            v = pixel[1] + settings.sigma_v_px * rng.standard_normal(samples)
            z = depth + settings.sigma_depth_m * rng.standard_normal(samples)
            cloud = back_project(np.stack([u, v], axis=-1), z, f)
            sample_cov = np.cov(cloud, rowvar=False)
            model = camera_covariance(back_project(np.array(pixel), np.array(depth), f), f, settings)
            scale = np.sqrt(np.outer(np.diag(model), np.diag(model)))
            worst = max(worst, float(np.max(np.abs(sample_cov - model) / scale)))
    return worst


def run(quick: bool = False) -> dict[str, Any]:
    repeats = 5 if quick else 50
    # measurement_information is the per-observation path of the services; keep it warm and report it too.
    camera = CovarianceSettings()
    observe = lambda: measurement_information(  # noqa: E731
        np.array([700.0, 300.0]), np.array(0.6), ZED2_HD720_PINHOLE, camera
    )
    return {
        **dmp_figures(repeats),
        "fusion_batch_us_per_tick": fusion_us_per_tick(repeats),
        "viewpoint_step_us": viewpoint_step_us(repeats),
        "measurement_information_us": median_ms(lambda: [observe() for _ in range(100)], repeats) * 10,
        "covariance_mc_max_rel_err": covariance_mc_max_rel_err(50_000 if quick else 200_000),
    }
