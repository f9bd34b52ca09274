"""Measurement covariance of a back-projected pixel + depth (SPEC section 2).

A fingertip seen at pixel ``(u, v)`` with depth ``Z`` (along the optical axis)
is back-projected through the pinhole model (OpenCV optical frame: x right,
y down, z forward; pixels are assumed undistorted)::

    X = a Z,  Y = b Z,  a = (u - cx) / fx,  b = (v - cy) / fy

with independent zero-mean Gaussian noise ``sigma_u``, ``sigma_v`` on the
pixel and ``sigma_d`` on the depth. Writing ``s_a = sigma_u / fx``,
``s_b = sigma_v / fy`` and ``r = (a, b, 1) = p / Z`` (the ray through the
pixel, scaled to unit depth), the exact second moments about the mean
``p = (aZ, bZ, Z)`` are (``a``, ``b``, ``Z`` independent, so e.g.
``var X = E[a^2] E[Z^2] - E[a]^2 E[Z]^2``)::

    Sigma_ray = sigma_d^2 r r^T + (Z^2 + sigma_d^2) diag(s_a^2, s_b^2, 0)

i.e. the depth noise acts along the viewing ray and the pixel noise
laterally, growing with distance. ``"ray"`` (the default) is this matrix;
``"diagonal"`` keeps only its diagonal, as the paper's reference code does.

A missing depth carries no information along the ray. Because the fusion is
in information form, :func:`measurement_information` returns the information
matrix (inverse covariance) of every observation: for a valid depth the
inverse of the camera covariance; for a missing one a rank-2 matrix with
exactly zero information along the ray, and the lateral (pixel-only)
information of a point placed at a nominal depth on that ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import ConfigDict, Field, model_validator

from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics, CameraNoise

NDArrayBool = NDArray[np.bool_]
CovarianceModel = Literal["ray", "diagonal"]


class CovarianceSettings(CameraNoise):
    """Noise model of one RGB-D camera (SPEC section 2): its noise (the paper's by default) and how the
    measurement covariance is built from it.

    The intrinsics are not part of it: they come with each observation, and so does the camera's identified
    noise, which replaces the noise here unless ``use_identified_noise`` is false (:meth:`for_observation`).
    The services embed it as their ``camera_model`` section.
    """

    # Unlike a camera's noise, the model may be infinite where it means "no information" (missing_depth_...).
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=True)

    sigma_u_px: float = Field(default=40.0, gt=0, allow_inf_nan=False, description="Pixel noise std along u.")
    sigma_v_px: float = Field(default=40.0, gt=0, allow_inf_nan=False, description="Pixel noise std along v.")
    sigma_depth_m: float = Field(default=0.3, gt=0, allow_inf_nan=False, description="Depth noise std.")
    model: CovarianceModel = Field(
        default="ray", description="'ray': exact second moments; 'diagonal': their diagonal (reference code)."
    )
    occlusion_factor: float = Field(
        default=2.0,
        ge=1.0,
        allow_inf_nan=False,
        description="Covariance multiplier of an occluded observation (the paper's 2^mu).",
    )
    depth_min_m: float = Field(
        default=0.2, gt=0, allow_inf_nan=False, description="Depths below this count as missing."
    )
    depth_max_m: float = Field(default=20.0, gt=0, description="Depths above this count as missing.")
    nominal_depth_m: float = Field(
        default=1.0,
        gt=0,
        allow_inf_nan=False,
        description="Depth at which a missing-depth observation is placed on its ray when no prediction gives "
        "one; it sets the lateral information (pixel noise times depth).",
    )
    missing_depth_ray_sigma_m: float = Field(
        default=math.inf,
        gt=0,
        description="Std along the ray of an observation without depth: inf gives it no information there; "
        "a finite value makes the information invertible at the price of a weak pull towards the "
        "nominal depth.",
    )

    use_identified_noise: bool = Field(
        default=True,
        description="Use the noise an observation carries (its camera's, identified by `laif "
        "calibrate noise`) instead of the sigmas here; false: always these (the "
        "paper's conservative choice by default).",
    )

    @model_validator(mode="after")
    def _depth_range(self) -> CovarianceSettings:
        if not self.depth_max_m > self.depth_min_m:
            raise ValueError(f"depth_max_m={self.depth_max_m!r} must exceed depth_min_m={self.depth_min_m!r}")
        return self

    def with_noise(self, noise: CameraNoise) -> CovarianceSettings:
        """This model with another camera noise (it must be positive)."""
        return self.model_copy(update=noise.model_dump())

    def for_observation(self, noise: CameraNoise | None) -> CovarianceSettings:
        """The model an observation carrying ``noise`` (its camera's identified noise, or None) is fused with."""
        return self if noise is None or not self.use_identified_noise else self.with_noise(noise)


@dataclass(frozen=True)
class Measurement:
    """Observations ready for fusion, all arrays sharing the leading shape ``(...)``.

    Attributes
    ----------
    point : (..., 3) measured position (at the nominal depth when the depth is missing).
    information : (..., 3, 3) symmetric PSD information matrix (rank 2 when the depth is missing).
    depth_valid : (...,) bool, False where the depth was missing or out of range.
    """

    point: FloatArray
    information: FloatArray
    depth_valid: NDArrayBool


def _last_axis(values: FloatArray, size: int, name: str) -> FloatArray:
    array = np.asarray(values, dtype=float)
    if array.ndim == 0 or array.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {array.shape}")
    return array


def _rotation(rotation: FloatArray, dim: int, name: str) -> FloatArray:
    array = np.asarray(rotation, dtype=float)
    if array.ndim < 2 or array.shape[-2:] != (dim, dim):
        raise ValueError(f"{name} must have shape (..., {dim}, {dim}), got {array.shape}")
    return array


def back_project(pixels: FloatArray, depth: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """Camera-frame point of pixels at depth ``Z`` (along the optical axis).

    Parameters
    ----------
    pixels : (..., 2) array of undistorted ``(u, v)`` in px.
    depth : (...,) array of ``Z`` in m; NaN propagates to NaN coordinates.
    intrinsics : pinhole intrinsics.

    Returns
    -------
    (..., 3) array ``(X, Y, Z)``, OpenCV optical frame.
    """
    uv = _last_axis(pixels, 2, "pixels")
    z = np.asarray(depth, dtype=float)
    a = (uv[..., 0] - intrinsics.cx_px) / intrinsics.fx_px
    b = (uv[..., 1] - intrinsics.cy_px) / intrinsics.fy_px
    return np.stack(np.broadcast_arrays(a * z, b * z, z), axis=-1)


def project(points: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """Pixels ``(u, v)`` of camera-frame points; NaN for points with ``Z <= 0`` (no image).

    Parameters
    ----------
    points : (..., 3) array, OpenCV optical frame.
    intrinsics : pinhole intrinsics.

    Returns
    -------
    (..., 2) array in px.
    """
    p = _last_axis(points, 3, "points")
    # NaN rather than an error: simulations project whole trajectories, some behind the camera.
    z = np.where(p[..., 2] > 0.0, p[..., 2], np.nan)
    return np.stack(
        [intrinsics.fx_px * p[..., 0] / z + intrinsics.cx_px, intrinsics.fy_px * p[..., 1] / z + intrinsics.cy_px],
        axis=-1,
    )


def viewing_ray(pixels: FloatArray, intrinsics: CameraIntrinsics) -> FloatArray:
    """Unit viewing rays through pixels, (..., 2) -> (..., 3), camera frame."""
    ray = back_project(pixels, 1.0, intrinsics)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True)


def depth_is_valid(depth: FloatArray, settings: CovarianceSettings) -> NDArrayBool:
    """True where a depth is finite and inside ``[depth_min_m, depth_max_m]``, (...,) -> (...,) bool."""
    z = np.asarray(depth, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.isfinite(z) & (z >= settings.depth_min_m) & (z <= settings.depth_max_m)


def occlusion_scale(occluded: bool | NDArrayBool, settings: CovarianceSettings) -> FloatArray:
    """Covariance multiplier ``occlusion_factor ** mu``, (...,) bool -> (...,) float."""
    return np.where(np.asarray(occluded, dtype=bool), settings.occlusion_factor, 1.0)


def _positive_depth_points(points: FloatArray, name: str) -> FloatArray:
    p = _last_axis(points, 3, name)
    # Cheap whole-array test first: this runs once per control tick on a single point.
    if np.isfinite(p).all() and (p[..., 2] > 0.0).all():
        return p
    bad = ~np.isfinite(p).all(axis=-1) | ~(p[..., 2] > 0.0)
    raise ValueError(f"{name} must be finite with depth Z > 0; first offending point: {p[bad][0].tolist()}")


def camera_covariance(
    points: FloatArray,
    intrinsics: CameraIntrinsics,
    settings: CovarianceSettings,
    occluded: bool | NDArrayBool = False,
) -> FloatArray:
    """Camera-frame covariance of back-projected points (model from ``settings``).

    Parameters
    ----------
    points : (..., 3) mean camera-frame points ``(X, Y, Z)``, ``Z > 0``.
    intrinsics : pinhole intrinsics (their distortion is not used).
    settings : noise model.
    occluded : bool or (...,) bool; occluded covariances are scaled by ``occlusion_factor``.

    Returns
    -------
    (..., 3, 3) symmetric positive-definite covariances in m^2.
    """
    p = _positive_depth_points(points, "points")
    sa2, sb2 = (settings.sigma_u_px / intrinsics.fx_px) ** 2, (settings.sigma_v_px / intrinsics.fy_px) ** 2
    sd2 = settings.sigma_depth_m**2
    z = p[..., 2]
    ray = p / z[..., None]
    lateral = z**2 + sd2
    if settings.model == "ray":
        cov = sd2 * ray[..., :, None] * ray[..., None, :]
        cov[..., 0, 0] += sa2 * lateral
        cov[..., 1, 1] += sb2 * lateral
    else:
        cov = np.zeros(p.shape[:-1] + (3, 3))
        cov[..., 0, 0] = sa2 * lateral + sd2 * ray[..., 0] ** 2
        cov[..., 1, 1] = sb2 * lateral + sd2 * ray[..., 1] ** 2
        cov[..., 2, 2] = sd2
    return cov * occlusion_scale(occluded, settings)[..., None, None]


def camera_covariance_derivative(
    points: FloatArray,
    intrinsics: CameraIntrinsics,
    settings: CovarianceSettings,
    occluded: bool | NDArrayBool = False,
) -> FloatArray:
    """Derivative of :func:`camera_covariance` with respect to the camera-frame point.

    Parameters
    ----------
    points : (..., 3) camera-frame points, ``Z > 0``.
    intrinsics : pinhole intrinsics (their distortion is not used).
    settings : noise model.
    occluded : bool or (...,) bool.

    Returns
    -------
    (..., 3, 3, 3) array ``D`` with ``D[..., i, k, j] = d Sigma_c[i, k] / d p[j]``.
    """
    p = _positive_depth_points(points, "points")
    sa2, sb2 = (settings.sigma_u_px / intrinsics.fx_px) ** 2, (settings.sigma_v_px / intrinsics.fy_px) ** 2
    sd2 = settings.sigma_depth_m**2
    z = p[..., 2]
    a, b = p[..., 0] / z, p[..., 1] / z
    if settings.model == "ray":
        ray = p / z[..., None]
        # d ray / d p: rows are ray components, columns the point coordinates.
        dray = np.zeros(p.shape[:-1] + (3, 3))
        dray[..., 0, 0] = dray[..., 1, 1] = 1.0 / z
        dray[..., 0, 2], dray[..., 1, 2] = -a / z, -b / z
        outer = dray[..., :, None, :] * ray[..., None, :, None]
        deriv = sd2 * (outer + np.swapaxes(outer, -3, -2))
        deriv[..., 0, 0, 2] += 2.0 * sa2 * z
        deriv[..., 1, 1, 2] += 2.0 * sb2 * z
    else:
        deriv = np.zeros(p.shape[:-1] + (3, 3, 3))
        deriv[..., 0, 0, 0] = 2.0 * sd2 * a / z
        deriv[..., 0, 0, 2] = 2.0 * (sa2 * z - sd2 * a**2 / z)
        deriv[..., 1, 1, 1] = 2.0 * sd2 * b / z
        deriv[..., 1, 1, 2] = 2.0 * (sb2 * z - sd2 * b**2 / z)
    return deriv * occlusion_scale(occluded, settings)[..., None, None, None]


def rotate_covariance(rotation: FloatArray, covariance: FloatArray) -> FloatArray:
    """``R Sigma R^T`` for 2-D or 3-D, batched and broadcast.

    Parameters
    ----------
    rotation : (..., D, D) rotation (e.g. world-from-camera).
    covariance : (..., D, D) covariance (or information) in the rotated-from frame.

    Returns
    -------
    (..., D, D) array in the rotated-to frame.
    """
    sigma = np.asarray(covariance, dtype=float)
    if sigma.ndim < 2 or sigma.shape[-1] != sigma.shape[-2] or sigma.shape[-1] not in (2, 3):
        raise ValueError(f"covariance must have shape (..., D, D) with D in (2, 3), got {sigma.shape}")
    r = _rotation(rotation, sigma.shape[-1], "rotation")
    return r @ sigma @ np.swapaxes(r, -1, -2)


def information_from_covariance(covariance: FloatArray) -> FloatArray:
    """Inverse of SPD covariances through their Cholesky factor, (..., D, D) -> (..., D, D).

    ``Sigma = L L^T`` gives ``Sigma^-1 = L^-T L^-1``, symmetric PSD by
    construction (an explicit inverse would not be exactly symmetric).
    """
    sigma = np.asarray(covariance, dtype=float)
    if sigma.ndim < 2 or sigma.shape[-1] != sigma.shape[-2]:
        raise ValueError(f"covariance must have shape (..., D, D), got {sigma.shape}")
    try:
        chol = np.linalg.cholesky(sigma)
    except np.linalg.LinAlgError as exc:
        raise ValueError("covariance is not symmetric positive definite") from exc
    inv_chol = np.linalg.solve(chol, np.broadcast_to(np.eye(sigma.shape[-1]), sigma.shape))
    return np.swapaxes(inv_chol, -1, -2) @ inv_chol


def _missing_depth_information(
    ray: FloatArray, intrinsics: CameraIntrinsics, settings: CovarianceSettings, depth: FloatArray
) -> FloatArray:
    """Rank-2 information of points known only up to their ray, camera frame.

    The limit of ``(D + s^2 r r^T)^-1`` for ``s -> inf`` is
    ``V (V^T D V)^-1 V^T`` with ``V`` an orthonormal basis of the plane
    normal to ``r``, and ``D = Z^2 diag(s_a^2, s_b^2, 0)`` the pixel-only
    lateral covariance at depth ``Z``.
    """
    a = ray[..., 0]
    # (1, 0, -a) is normal to r = (a, b, 1) and never zero, so V needs no case split.
    v1 = np.stack([np.ones_like(a), np.zeros_like(a), -a], axis=-1)
    v1 /= np.linalg.norm(v1, axis=-1, keepdims=True)
    unit_ray = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    v2 = np.cross(unit_ray, v1)
    basis = np.stack([v1, v2], axis=-1)  # (..., 3, 2)
    lateral = np.stack(
        [
            (settings.sigma_u_px / intrinsics.fx_px * depth) ** 2,
            (settings.sigma_v_px / intrinsics.fy_px * depth) ** 2,
            np.zeros_like(depth),
        ],
        axis=-1,
    )
    reduced = np.swapaxes(basis, -1, -2) @ (lateral[..., :, None] * basis)  # (..., 2, 2), SPD
    info = basis @ np.linalg.solve(reduced, np.swapaxes(basis, -1, -2))
    info = 0.5 * (info + np.swapaxes(info, -1, -2))
    if math.isfinite(settings.missing_depth_ray_sigma_m):
        info += unit_ray[..., :, None] * unit_ray[..., None, :] / settings.missing_depth_ray_sigma_m**2
    return info


def measurement_information(
    pixels: FloatArray,
    depth: FloatArray,
    intrinsics: CameraIntrinsics,
    settings: CovarianceSettings,
    occluded: bool | NDArrayBool = False,
    camera_rotation: FloatArray | None = None,
    camera_position: FloatArray | None = None,
    nominal_depth: FloatArray | None = None,
) -> Measurement:
    """Point and information matrix of fingertip observations, for :mod:`laif.common.fusion`.

    Parameters
    ----------
    pixels : (..., 2) finite undistorted pixels ``(u, v)``.
    depth : (...,) depths in m; NaN, inf, <= 0 or outside the configured range
        count as missing (no information along the ray).
    intrinsics : pinhole intrinsics of the image the pixels refer to (their distortion is not used).
    settings : noise model.
    occluded : bool or (...,) bool; occluded information is divided by ``occlusion_factor``.
    camera_rotation : optional (..., 3, 3) world-from-camera rotation; given,
        point and information are returned in the world frame.
    camera_position : optional (..., 3) camera origin in the world frame (needs ``camera_rotation``).
    nominal_depth : optional (...,) depth in m at which to place missing-depth
        points (e.g. the model prediction's depth); default ``settings.nominal_depth_m``.

    Returns
    -------
    Measurement with point (..., 3), information (..., 3, 3), depth_valid (...,).
    """
    uv = _last_axis(pixels, 2, "pixels")
    if not np.isfinite(uv).all():
        raise ValueError(f"pixels must be finite, got {uv[~np.isfinite(uv).all(axis=-1)][0].tolist()}")
    z = np.broadcast_to(np.asarray(depth, dtype=float), uv.shape[:-1])
    valid = depth_is_valid(z, settings)
    z_nominal = np.broadcast_to(
        np.asarray(settings.nominal_depth_m if nominal_depth is None else nominal_depth, dtype=float),
        uv.shape[:-1],
    )
    if not (np.isfinite(z_nominal) & (z_nominal > 0.0)).all():
        raise ValueError(f"nominal_depth must be finite and > 0, got {np.asarray(nominal_depth).tolist()!r}")
    point = back_project(uv, np.where(valid, z, z_nominal), intrinsics)
    ray = back_project(uv, 1.0, intrinsics)
    info = _missing_depth_information(ray, intrinsics, settings, z_nominal)
    if valid.any():
        info[valid] = information_from_covariance(camera_covariance(point[valid], intrinsics, settings))
    info = info / occlusion_scale(np.broadcast_to(occluded, uv.shape[:-1]), settings)[..., None, None]
    if camera_rotation is not None:
        rotation = _rotation(camera_rotation, 3, "camera_rotation")
        info = rotate_covariance(rotation, info)
        point = (rotation @ point[..., None])[..., 0]
        if camera_position is not None:
            point = point + _last_axis(camera_position, 3, "camera_position")
    elif camera_position is not None:
        raise ValueError("camera_position given without camera_rotation")
    return Measurement(point=point, information=info, depth_valid=valid)
