"""The observation message of a seen fingertip, from its undistorted pixel and depth.

Perception builds every observation of a seen hand here (after its detector
and the depth check), and so do the offline study and the offline fusion of
recorded pixels: the back-projection is the same for all of them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from laif.common.covariance import back_project, viewing_ray
from laif.common.messages import CameraIntrinsics, FingertipObservation


def seen_fingertip(
    pixel_uv_px: tuple[float, float], depth_m: float | None, intrinsics: CameraIntrinsics, **fields: Any
) -> FingertipObservation:
    """The observation of a fingertip seen at the undistorted ``pixel_uv_px`` with ``depth_m`` along the optical
    axis (None, NaN or not positive: missing), its unit viewing ray and, with a depth, its camera-frame point.

    ``fields`` are the message's other fields (``stamp_ns``, ``camera``, ``seq``, ``occluded`` ...).
    """
    uv = np.asarray(pixel_uv_px, dtype=float)
    if depth_m is not None and not (math.isfinite(depth_m) and depth_m > 0.0):
        depth_m = None
    ray = viewing_ray(uv, intrinsics)
    point = None if depth_m is None else back_project(uv, depth_m, intrinsics)
    return FingertipObservation(
        hand_detected=True,
        pixel_uv_px=(float(uv[0]), float(uv[1])),
        depth_m=depth_m,
        ray_camera=(float(ray[0]), float(ray[1]), float(ray[2])),
        point_camera_m=None if point is None else (float(point[0]), float(point[1]), float(point[2])),
        intrinsics=intrinsics,
        **fields,
    )
