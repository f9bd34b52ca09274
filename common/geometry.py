"""Rotations and small linear-algebra helpers shared by every module.

Conventions: rotation matrices map frame-B coordinates to frame-A
(``p_A = R_AB @ p_B``); quaternions are ordered ``(w, x, y, z)`` and are
Hamilton quaternions; angular velocities are world-frame vectors unless a name
says otherwise.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def skew(v: FloatArray) -> FloatArray:
    """Skew-symmetric matrix ``S(v)`` with ``S(v) @ w == cross(v, w)``.

    Parameters
    ----------
    v : (..., 3) array

    Returns
    -------
    (..., 3, 3) array
    """
    v = np.asarray(v, dtype=float)
    s = np.zeros(v.shape[:-1] + (3, 3))
    s[..., 0, 1], s[..., 0, 2] = -v[..., 2], v[..., 1]
    s[..., 1, 0], s[..., 1, 2] = v[..., 2], -v[..., 0]
    s[..., 2, 0], s[..., 2, 1] = -v[..., 1], v[..., 0]
    return s


def vee(s: FloatArray) -> FloatArray:
    """Inverse of :func:`skew` applied to the antisymmetric part of ``s`` (..., 3, 3) -> (..., 3)."""
    s = np.asarray(s, dtype=float)
    return 0.5 * np.stack(
        [s[..., 2, 1] - s[..., 1, 2], s[..., 0, 2] - s[..., 2, 0], s[..., 1, 0] - s[..., 0, 1]],
        axis=-1,
    )


def so3_exp(omega: FloatArray) -> FloatArray:
    """Rotation matrix ``exp(S(omega))`` (Rodrigues), (3,) -> (3, 3)."""
    omega = np.asarray(omega, dtype=float)
    theta = float(np.linalg.norm(omega))
    s = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + s + 0.5 * s @ s
    return np.eye(3) + (np.sin(theta) / theta) * s + ((1.0 - np.cos(theta)) / theta**2) * s @ s


def so3_log(rotation: FloatArray) -> FloatArray:
    """Rotation vector of a rotation matrix, (3, 3) -> (3,), angle in [0, pi]."""
    r = np.asarray(rotation, dtype=float)
    cos_theta = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    if theta < 1e-8:
        return vee(r - np.eye(3))
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes; read the axis from R + I.
        b = (r + np.eye(3)) / 2.0
        axis = b[int(np.argmax(np.diag(b)))]
        axis = axis / np.linalg.norm(axis)
        return theta * axis
    return theta / (2.0 * np.sin(theta)) * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])


def quat_wxyz_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrix of a quaternion ``(w, x, y, z)``; normalises first. (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat_wxyz(rotation: FloatArray) -> FloatArray:
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix, (3, 3) -> (4,)."""
    r = np.asarray(rotation, dtype=float)
    trace = np.trace(r)
    if trace > 0.0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[k, k])
        q = np.empty(4)
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def rotation_2d(theta: float | FloatArray) -> FloatArray:
    """Planar rotation matrix, scalar or (...,) angles -> (..., 2, 2)."""
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def look_at_rotation(
    camera_position: FloatArray, target: FloatArray, up_hint: FloatArray = (0.0, 0.0, 1.0)
) -> FloatArray:
    """World-from-camera rotation of an OpenCV optical frame (z forward, x right, y down) looking at ``target``."""
    z = np.asarray(target, dtype=float) - np.asarray(camera_position, dtype=float)
    z = z / np.linalg.norm(z)
    up = np.asarray(up_hint, dtype=float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)
