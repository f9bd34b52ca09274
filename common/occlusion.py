"""The occlusion rule of the reference (paper section IV), shared by the real detector and the simulation.

The fingertip counts as occluded when its pixel lies inside a detected
object's box and the fingertip is deeper than the object (the depth read at
the box centre). A fingertip without a usable depth inside a box counts as
occluded too: nothing shows it is in front of the object.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NamedTuple


class Box(NamedTuple):
    """An axis-aligned image box in pixels with the depth (m) read at its centre (``None``: unknown)."""

    x_min: float
    y_min: float
    x_max: float
    y_max: float
    depth_m: float | None


def contains(box: Box, u: float, v: float) -> bool:
    return box.x_min <= u <= box.x_max and box.y_min <= v <= box.y_max


def is_occluded(u: float, v: float, fingertip_depth_m: float | None, boxes: Iterable[Box]) -> bool:
    """Whether the fingertip at pixel ``(u, v)`` with the given depth is hidden by any of ``boxes``.

    A missing, NaN or infinite fingertip depth inside a box counts as
    occluded; a box whose own depth is unknown occludes only such fingertips.
    """
    depth_known = fingertip_depth_m is not None and math.isfinite(fingertip_depth_m)
    for box in boxes:
        if not contains(box, u, v):
            continue
        if not depth_known:
            return True
        if box.depth_m is not None and math.isfinite(box.depth_m) and fingertip_depth_m > box.depth_m:
            return True
    return False
