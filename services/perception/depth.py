"""Depth at an image point, robust to holes and spikes: the median of the valid depths in a small window."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator


class DepthSettings(BaseModel):
    """How a depth is read at a pixel.

    The window is ``window_px`` x ``window_px`` pixels centred on the pixel
    (clipped at the image border). A depth counts as valid when it is finite
    and inside ``[min_m, max_m]`` (zeros, NaN and inf are holes; values outside
    the range are spikes); the reading is the median of the valid ones, and
    missing when fewer than ``min_valid_fraction`` of the window are valid.
    """

    model_config = ConfigDict(extra="forbid")

    window_px: int = Field(default=5, ge=1, le=51, description="Odd window side in pixels.")
    min_valid_fraction: float = Field(default=0.25, gt=0.0, le=1.0)
    min_m: float = Field(default=0.2, gt=0.0)
    max_m: float = Field(default=20.0, gt=0.0)

    @model_validator(mode="after")
    def _consistent(self) -> DepthSettings:
        if self.window_px % 2 == 0:
            raise ValueError(f"window_px must be odd, got {self.window_px}")
        if self.max_m <= self.min_m:
            raise ValueError(f"max_m ({self.max_m}) must exceed min_m ({self.min_m})")
        return self


def depth_in_range(depth_m: float | None, settings: DepthSettings) -> float | None:
    """``depth_m`` if it is a valid depth, else None (a missing depth is never replaced by another value)."""
    if depth_m is None or not math.isfinite(depth_m) or not settings.min_m <= depth_m <= settings.max_m:
        return None
    return float(depth_m)


def robust_depth(depth_image: NDArray[np.floating] | None, u: float, v: float, settings: DepthSettings) -> float | None:
    """Depth (m) at pixel ``(u, v)`` of a float depth image in metres, or None when missing.

    None when there is no depth image, the pixel is outside it, or too few
    pixels of the window hold a valid depth.
    """
    if depth_image is None or not (math.isfinite(u) and math.isfinite(v)):
        return None
    height, width = depth_image.shape[:2]
    col, row = int(math.floor(u + 0.5)), int(math.floor(v + 0.5))
    if not (0 <= col < width and 0 <= row < height):
        return None
    half = settings.window_px // 2
    patch = depth_image[max(0, row - half) : row + half + 1, max(0, col - half) : col + half + 1]
    with np.errstate(invalid="ignore"):
        valid = patch[np.isfinite(patch) & (patch >= settings.min_m) & (patch <= settings.max_m)]
    if valid.size == 0 or valid.size < settings.min_valid_fraction * patch.size:
        return None
    return float(np.median(valid))


def depth_in_metres(raw: NDArray[np.integer], scale_m: float = 0.001) -> NDArray[np.float32]:
    """An integer depth image (``scale_m`` metres per unit, default millimetres; 0 = no depth) as float32
    metres with NaN holes."""
    depth = raw.astype(np.float32) * np.float32(scale_m)
    depth[raw == 0] = np.nan
    return depth
