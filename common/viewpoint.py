"""Active-perception gradient and camera control law (SPEC eqs. 9-11).

Objective ``V = det P`` (or ``log det P``) of the fused covariance
``P = (Q^-1 + Sigma^-1)^-1`` with ``Sigma = R Sigma_c R^T``. The gradient is
taken on SO(3) for a world-frame perturbation ``R -> exp(S(delta)) R``, so
that ``V(exp(S(delta)) R) = V(R) + g . delta + O(|delta|^2)``. In 2-D the
perturbation is ``R(theta) -> R(h) R(theta)`` and ``g = dV/dtheta`` is a scalar.

Exact gradient. ``dSigma = G Sigma - Sigma G`` with ``G = S(delta)``;
Jacobi's formula and ``dP = P Sigma^-1 dSigma Sigma^-1 P`` give
``dV = det P tr(M dSigma)`` with ``M = Sigma^-1 P Sigma^-1`` (symmetric), and
``tr(M [G, Sigma]) = tr(G (Sigma M - M Sigma))``. Since ``Sigma M = P Sigma^-1``
and ``M Sigma = (Sigma M)^T``, and ``tr(S(delta) B) = -2 delta . vee(B)``::

    g = -4 det P vee(P Sigma^-1) = -4 det P vee(Q (Q + Sigma)^-1)

(``log det``: drop the factor ``det P``). ``vee`` takes the antisymmetric
part, so ``g = 0`` whenever ``Q`` and ``Sigma`` commute (aligned axes).

Paper form (eq. 11): ``dP = P^2 Sigma^-2 dSigma``, i.e. ``M`` replaced by
``X = P Sigma^-2``, giving ``g = -2 det P vee(Sigma P Sigma^-2 - P Sigma^-1)``;
it equals the exact gradient only when ``Q`` and ``Sigma`` commute.

Quaternion convention: the paper's ``J_q^T d det P / dq`` with
``q' = 1/2 J_q omega`` and ``J_q^T J_q = I`` equals ``2 g``; the paper's gain
``ka`` therefore corresponds to ``gain = 2 ka`` here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from laif.common.covariance import CovarianceSettings, camera_covariance, camera_covariance_derivative
from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics

Objective = Literal["det", "logdet"]
GradientForm = Literal["exact", "paper"]
StepGradient = Literal["exact", "paper", "full"]


def _square(matrix: FloatArray, name: str) -> FloatArray:
    m = np.asarray(matrix, dtype=float)
    if m.ndim < 2 or m.shape[-1] != m.shape[-2] or m.shape[-1] not in (2, 3):
        raise ValueError(f"{name} must have shape (..., D, D) with D in (2, 3), got {m.shape}")
    return m


# Index pairs of vee: (B[2, 1], B[0, 2], B[1, 0]) against their transposes.
_VEE_ROWS = np.array([2, 0, 1])
_VEE_COLS = np.array([1, 2, 0])


def _rotation_vee(b: FloatArray) -> FloatArray:
    """Generator coordinates of the antisymmetric part: (..., 3, 3) -> (..., 3); (..., 2, 2) -> (...,).

    Same as :func:`laif.common.geometry.vee` in 3-D; fancy indexing is several
    times faster than its ``np.stack`` on a single matrix (control-loop path).
    """
    if b.shape[-1] == 3:
        return 0.5 * (b[..., _VEE_ROWS, _VEE_COLS] - b[..., _VEE_COLS, _VEE_ROWS])
    return 0.5 * (b[..., 1, 0] - b[..., 0, 1])


def _cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a x b`` of two (3,) vectors; ``np.cross`` costs ~15 us per call, this ~1 us."""
    return a[_VEE_COLS] * b[_VEE_ROWS] - a[_VEE_ROWS] * b[_VEE_COLS]


def _check_objective(objective: str) -> None:
    if objective not in ("det", "logdet"):
        raise ValueError(f"objective must be 'det' or 'logdet', got {objective!r}")


def rotation_gradient(
    Q: FloatArray, sigma: FloatArray, objective: Objective = "det", form: GradientForm = "exact"
) -> tuple[FloatArray, FloatArray]:
    """Objective and its gradient with respect to a world-frame rotation of ``Sigma``.

    Parameters
    ----------
    Q : (..., D, D) SPD model covariance (may already hold other sensors' information).
    sigma : (..., D, D) SPD world-frame measurement covariance ``R Sigma_c R^T``.
    objective : ``"det"`` (``det P``) or ``"logdet"`` (``log det P``).
    form : ``"exact"`` or ``"paper"`` (eq. 11).

    Returns
    -------
    value : (...,) objective.
    gradient : (..., 3) for D = 3, (...,) (``dV/dtheta``) for D = 2.
    """
    _check_objective(objective)
    q, s = _square(Q, "Q"), _square(sigma, "sigma")
    # K^T = (Q + Sigma)^-1 Q with K = Q (Q + Sigma)^-1 = P Sigma^-1; det P = det K det Sigma.
    try:
        gain_t = np.linalg.solve(q + s, q)
    except np.linalg.LinAlgError:
        raise ValueError("Q + sigma is singular: Q and sigma must be symmetric positive definite") from None
    det_p = np.linalg.det(gain_t) * np.linalg.det(s)
    if not np.all(det_p > 0.0):
        raise ValueError("Q and sigma must be symmetric positive definite (det P <= 0)")
    if form == "exact":
        # vee(K) = -vee(K^T).
        direction = 4.0 * _rotation_vee(gain_t)
    elif form == "paper":
        # Sigma P Sigma^-2 = Sigma K Sigma^-1 = Sigma (Sigma^-1 K^T)^T.
        sps = s @ np.swapaxes(np.linalg.solve(s, gain_t), -1, -2)
        direction = -2.0 * _rotation_vee(sps - np.swapaxes(gain_t, -1, -2))
    else:
        raise ValueError(f"form must be 'exact' or 'paper', got {form!r}")
    if objective == "logdet":
        return np.log(det_p), direction
    return det_p, (det_p[..., None] if s.shape[-1] == 3 else det_p) * direction


def point_motion_gradient(
    Q: FloatArray,
    camera_rotation: FloatArray,
    point_camera: FloatArray,
    lever: FloatArray,
    intrinsics: CameraIntrinsics,
    settings: CovarianceSettings,
    occluded: bool = False,
    objective: Objective = "det",
) -> FloatArray:
    """Extra gradient term from ``Sigma_c`` following the point while the camera turns about the pivot.

    The camera rotates about ``pc``: ``R -> exp(S(delta)) R`` and
    ``pp -> pc + exp(S(delta)) (pp - pc)``, so the camera-frame point
    ``R^T (p - pp)`` moves by ``R^T S(p - pc) delta``. With
    ``h_j = tr(M_c dSigma_c/dp_j)``, ``M_c = R^T Sigma^-1 P Sigma^-1 R``, the
    term is ``det P (R h) x (p - pc)`` (``log det``: without ``det P``).
    Add it to :func:`rotation_gradient`'s exact gradient.

    Parameters
    ----------
    Q : (3, 3) SPD model covariance.
    camera_rotation : (3, 3) world-from-camera rotation ``R``.
    point_camera : (3,) point in the camera frame, ``Z > 0``.
    lever : (3,) ``p - pc``, point minus pivot, world frame.
    intrinsics, settings, occluded : camera and its noise model (see :func:`camera_covariance`).
    objective : ``"det"`` or ``"logdet"``.

    Returns
    -------
    (3,) gradient term.
    """
    _check_objective(objective)
    r = np.asarray(camera_rotation, dtype=float)
    sigma_c = camera_covariance(point_camera, intrinsics, settings, occluded)
    d_sigma_c = camera_covariance_derivative(point_camera, intrinsics, settings, occluded)
    q_c = r.T @ np.asarray(Q, dtype=float) @ r
    # In the camera frame M_c = Sigma_c^-1 P_c Sigma_c^-1 = Sigma_c^-1 K_c with K_c = Q_c (Q_c + Sigma_c)^-1.
    gain_c_t = np.linalg.solve(q_c + sigma_c, q_c)
    m_c = np.linalg.solve(sigma_c, gain_c_t.T)
    h = np.einsum("ik,ikj->j", m_c, d_sigma_c)
    term = _cross3(r @ h, np.asarray(lever, dtype=float))
    if objective == "logdet":
        return term
    return np.linalg.det(gain_c_t) * np.linalg.det(sigma_c) * term


def pivot_twist(
    gradient: FloatArray | float, camera_position: FloatArray, pivot: FloatArray, gain: float
) -> tuple[FloatArray | float, FloatArray]:
    """Camera twist that descends the gradient by rotating about the pivot (eq. 9).

    ``omega = -gain * g`` and ``v = S(pc - pp) omega = omega x (pp - pc)``:
    the camera origin moves on a sphere (circle in 2-D) about ``pc``.

    Parameters
    ----------
    gradient : (3,) world-frame gradient, or a scalar ``dV/dtheta`` in 2-D.
    camera_position : (D,) camera origin ``pp``, world frame.
    pivot : (D,) pivot ``pc``.
    gain : ``ka`` >= 0 (``2 ka`` of the paper, see the module docstring).

    Returns
    -------
    omega : (3,) angular velocity (rad/s), or scalar ``theta'`` in 2-D.
    v : (D,) linear velocity of the camera origin (m/s).
    """
    if not (np.isfinite(gain) and gain >= 0.0):
        raise ValueError(f"gain must be finite and >= 0, got {gain!r}")
    arm = np.asarray(camera_position, dtype=float) - np.asarray(pivot, dtype=float)
    g = np.asarray(gradient, dtype=float)
    if arm.shape == (3,) and g.shape == (3,):
        omega = -gain * g
        return omega, _cross3(omega, arm)
    if arm.shape == (2,) and g.shape == ():
        omega_z = -gain * float(g)
        return omega_z, omega_z * np.array([-arm[1], arm[0]])
    raise ValueError(
        f"pivot_twist needs a (3,) gradient with (3,) positions or a scalar with (2,) positions, "
        f"got gradient {g.shape}, positions {arm.shape}"
    )


def saturate_twist(
    omega: FloatArray | float, v: FloatArray, max_angular: float, max_linear: float
) -> tuple[FloatArray | float, FloatArray]:
    """Scale the whole twist by one factor so that ``|omega| <= max_angular`` and ``|v| <= max_linear``.

    A common factor keeps the direction and ``v = omega x (pp - pc)``, i.e.
    the camera keeps rotating about the pivot; clipping each part separately
    would break that.

    Parameters
    ----------
    omega : (3,) or scalar (2-D) angular velocity.
    v : (D,) linear velocity.
    max_angular, max_linear : limits > 0 (``inf`` for none).

    Returns
    -------
    The scaled ``(omega, v)``.
    """
    if not (max_angular > 0.0 and max_linear > 0.0):
        raise ValueError(f"speed limits must be > 0, got max_angular={max_angular!r}, max_linear={max_linear!r}")
    w = np.asarray(omega, dtype=float)
    lin = np.asarray(v, dtype=float)
    norm_w, norm_v = math.sqrt(float(np.sum(w * w))), math.sqrt(float(lin @ lin))
    factor = min(1.0, max_angular / norm_w if norm_w > 0.0 else 1.0, max_linear / norm_v if norm_v > 0.0 else 1.0)
    scaled_w = float(w) * factor if w.ndim == 0 else w * factor
    return scaled_w, lin * factor


class ViewpointSettings(BaseModel):
    """The control law of :func:`viewpoint_step`; the viewpoint service embeds it as its ``control`` section.

    The defaults are the services': the scale-free ``logdet`` objective with
    its gain. The paper's ``ka = 5e4`` (no occlusion) is ``gain=1e5`` with
    ``objective="det"`` (see the module docstring for the factor 2).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    gain: float = Field(
        default=0.5,
        ge=0,
        allow_inf_nan=False,
        description="Multiplies the SO(3) gradient: 0.5 for logdet; the paper's 1e5 with det.",
    )
    objective: Objective = Field(default="logdet", description="'det' (paper) or 'logdet' (scale-free).")
    gradient: StepGradient = Field(
        default="exact",
        description="'exact' (measured best: README 'Which gradient', laif bench gradients), 'paper' (eq. 11) or "
        "'full' (exact plus the motion of the point in the camera frame; 3-D pinhole model only).",
    )
    max_angular_rad_s: float = Field(default=0.5, gt=0, description="Twist saturation, angular part.")
    max_linear_m_s: float = Field(default=0.25, gt=0, description="Twist saturation, linear part.")


@dataclass(frozen=True)
class ViewpointResult:
    """One control tick: saturated twist (world frame), ``det P`` and the raw gradient."""

    omega: FloatArray | float
    v: FloatArray
    det_P: float
    gradient: FloatArray | float


def viewpoint_step(
    Q: FloatArray,
    camera_rotation: FloatArray,
    camera_position: FloatArray,
    pivot: FloatArray,
    camera_model: CovarianceSettings | FloatArray,
    point_world: FloatArray | None = None,
    occluded: bool = False,
    settings: ViewpointSettings = ViewpointSettings(),  # noqa: B008 - a frozen model: one shared default is safe
    intrinsics: CameraIntrinsics | None = None,
) -> ViewpointResult:
    """One active-perception tick: measurement covariance, ``det P``, gradient and saturated twist.

    Parameters
    ----------
    Q : (D, D) SPD model covariance at this tick (D = 3, or 2 for the planar simulation).
    camera_rotation : (D, D) world-from-camera rotation.
    camera_position : (D,) camera origin, world frame.
    pivot : (D,) pivot ``pc`` of the camera motion.
    camera_model : either the pinhole noise model (3-D; ``Sigma_c`` then follows
        the point's camera-frame position) or a fixed (D, D) camera-frame
        covariance, used as given (scale it yourself for an occlusion).
    point_world : (3,) point of interest (e.g. the model prediction), needed
        with the pinhole model; it must be in front of the camera.
    occluded : scales the pinhole model's covariance by its occlusion factor.
    settings : gain, objective, gradient form, speed limits.
    intrinsics : the camera's pinhole intrinsics, needed with the pinhole model.

    Returns
    -------
    ViewpointResult (omega (3,) or scalar in 2-D, v (D,), det_P, gradient).
    """
    r = np.asarray(camera_rotation, dtype=float)
    position = np.asarray(camera_position, dtype=float)
    if isinstance(camera_model, CovarianceSettings):
        if point_world is None or intrinsics is None:
            raise ValueError("point_world and intrinsics are required with a pinhole camera model")
        point = np.asarray(point_world, dtype=float)
        point_camera = r.T @ (point - position)
        sigma_c = camera_covariance(point_camera, intrinsics, camera_model, occluded)
    else:
        if occluded:
            raise ValueError("occluded needs the pinhole camera model; scale a fixed camera covariance yourself")
        if settings.gradient == "full":
            raise ValueError("gradient 'full' needs the pinhole camera model, not a fixed camera covariance")
        sigma_c = np.asarray(camera_model, dtype=float)
    form: GradientForm = "paper" if settings.gradient == "paper" else "exact"
    value, gradient = rotation_gradient(Q, r @ sigma_c @ r.T, settings.objective, form)
    if settings.gradient == "full":
        gradient = gradient + point_motion_gradient(
            Q,
            r,
            point_camera,
            point - np.asarray(pivot, dtype=float),
            intrinsics,
            camera_model,
            occluded,
            settings.objective,
        )
    omega, v = pivot_twist(gradient, position, pivot, settings.gain)
    omega, v = saturate_twist(omega, v, settings.max_angular_rad_s, settings.max_linear_m_s)
    det_p = float(np.exp(value)) if settings.objective == "logdet" else float(value)
    return ViewpointResult(omega=omega, v=v, det_P=det_p, gradient=gradient)
