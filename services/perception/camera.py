"""Intrinsics, undistortion and back-projection of image points (OpenCV optical frame: x right, y down, z forward)."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

from laif.common.messages import CameraIntrinsics

logger = logging.getLogger("laif.perception.camera")


def fit_intrinsics(intrinsics: CameraIntrinsics, width: int, height: int, scale: bool = True) -> CameraIntrinsics:
    """``intrinsics`` for an image of ``width`` x ``height`` pixels.

    A calibration made at another resolution is scaled (``fx, cx`` by the
    width ratio, ``fy, cy`` by the height ratio; the distortion coefficients
    act on normalised coordinates and stay), e.g. the ZED 2 HD720 values for
    a 640x360 video. With ``scale`` False a size mismatch is an error.
    """
    if (intrinsics.width_px, intrinsics.height_px) == (width, height):
        return intrinsics
    if not scale:
        raise ValueError(
            f"intrinsics are for {intrinsics.width_px}x{intrinsics.height_px} but the image is {width}x{height} "
            "(set scale_intrinsics = true or give the image's intrinsics)"
        )
    sx, sy = width / intrinsics.width_px, height / intrinsics.height_px
    if not math.isclose(sx, sy, rel_tol=0.02):
        logger.warning(
            "intrinsics for %dx%d scaled to a %dx%d image with another aspect ratio",
            intrinsics.width_px,
            intrinsics.height_px,
            width,
            height,
        )
    # OpenCV's pixel centres are at integer coordinates: scale about the corner of the image, -0.5.
    return intrinsics.model_copy(
        update={
            "fx_px": intrinsics.fx_px * sx,
            "fy_px": intrinsics.fy_px * sy,
            "cx_px": (intrinsics.cx_px + 0.5) * sx - 0.5,
            "cy_px": (intrinsics.cy_px + 0.5) * sy - 0.5,
            "width_px": width,
            "height_px": height,
        }
    )


def has_distortion(intrinsics: CameraIntrinsics) -> bool:
    return any(c != 0.0 for c in intrinsics.distortion_k1_k2_p1_p2_k3)


def undistort_pixels(pixels: Sequence[Sequence[float]] | np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Undistorted pixel coordinates of raw image pixels, (N, 2) -> (N, 2) (``cv2.undistortPoints``, P = K)."""
    uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if not has_distortion(intrinsics) or uv.size == 0:
        return uv.copy()
    import cv2  # only cameras with distortion get here

    k = np.array([[intrinsics.fx_px, 0.0, intrinsics.cx_px], [0.0, intrinsics.fy_px, intrinsics.cy_px], [0, 0, 1]])
    d = np.array(intrinsics.distortion_k1_k2_p1_p2_k3, dtype=np.float64)
    return cv2.undistortPoints(uv.reshape(-1, 1, 2), k, d, P=k).reshape(-1, 2)


Box4 = tuple[float, float, float, float]


def undistort_box(box: Box4, intrinsics: CameraIntrinsics) -> Box4:
    """The axis-aligned hull of a raw-image box after undistortion (corners and edge midpoints)."""
    x0, y0, x1, y1 = box
    if not has_distortion(intrinsics):
        return box
    xm, ym = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    points = undistort_pixels(
        [(x0, y0), (xm, y0), (x1, y0), (x1, ym), (x1, y1), (xm, y1), (x0, y1), (x0, ym)], intrinsics
    )
    (ux0, uy0), (ux1, uy1) = points.min(axis=0), points.max(axis=0)
    return float(ux0), float(uy0), float(ux1), float(uy1)
