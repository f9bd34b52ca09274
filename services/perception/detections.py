"""Occluder detections, the frame windows they are found in, and how a crop's boxes join the full frame's.

The detector looks either at the whole frame or at a crop around the
fingertip (:mod:`.occluders` decides which). Both are scaled by the same
factor to the model's input, so an object inside the crop is seen with the
same pixels as in the full frame. Boxes and windows are in raw (distorted)
image pixels, ``(x_min, y_min, x_max, y_max)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from laif.common.occlusion import Box
from laif.services.perception.depth import DepthSettings, robust_depth

STRIDE_PX = 32  # YOLOv8's coarsest feature stride: model input sides are multiples of it
EDGE_INPUT_PX = 2.0  # a box this close (in model-input pixels) to a crop's inner edge may be cut off by it

BoxPx = tuple[float, float, float, float]


@dataclass(frozen=True)
class Detection:
    """One detected object in raw (distorted) image pixels, with the depth at its box centre (None: missing)."""

    box_px: BoxPx
    class_name: str
    score: float
    depth_m: float | None

    def rule_box(self) -> Box:
        return Box(*self.box_px, self.depth_m)


@dataclass(frozen=True)
class DetectionSet:
    """Detections; ``stamp_ns`` is the capture of the oldest frame they come from (after a crop: the full pass)."""

    stamp_ns: int
    detections: tuple[Detection, ...]


def with_depths(
    found: list[tuple[BoxPx, str, float]], depth_m: NDArray[np.float32] | None, depth: DepthSettings
) -> tuple[Detection, ...]:
    """Detections ``(box, class, score)`` with the depth read at each box centre (robust window)."""
    return tuple(
        Detection(
            box,
            name,
            min(1.0, max(0.0, score)),
            robust_depth(depth_m, 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]), depth),
        )
        for box, name, score in found
    )


def box_iou(a: BoxPx, b: BoxPx) -> float:
    """Intersection over union of two boxes (0 when either is empty)."""
    inter = _intersection(a, b)
    union = _area(a) + _area(b) - inter
    return inter / union if union > 0.0 else 0.0


def _area(box: BoxPx) -> float:
    return max(0.0, box[2] - box[0]) * max(0.0, box[3] - box[1])


def _intersection(a: BoxPx, b: BoxPx) -> float:
    return _area((max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])))


@dataclass(frozen=True)
class Region:
    """A window ``[x0, x1) x [y0, y1)`` of a frame (integer pixels) and the model input ``(height, width)``.

    ``full`` is true for the whole frame. The window is scaled to fit the
    input (letterboxed, the same factor on both axes).
    """

    x0: int
    y0: int
    x1: int
    y1: int
    input_hw: tuple[int, int]
    full: bool

    def holds(self, box: BoxPx) -> bool:
        """Whether ``box`` lies inside the window."""
        return self.x0 <= box[0] and self.y0 <= box[1] and box[2] <= self.x1 and box[3] <= self.y1

    def cuts(self, box: BoxPx, frame_hw: tuple[int, int]) -> bool:
        """Whether ``box`` reaches an edge of the window that is not the frame's (the object may go on beyond)."""
        height, width = frame_hw
        edge = EDGE_INPUT_PX * (self.x1 - self.x0) / self.input_hw[1]
        return (
            (self.x0 > 0 and box[0] <= self.x0 + edge)
            or (self.y0 > 0 and box[1] <= self.y0 + edge)
            or (self.x1 < width and box[2] >= self.x1 - edge)
            or (self.y1 < height and box[3] >= self.y1 - edge)
        )


def _input_side(length_px: float, scale: float) -> int:
    return max(STRIDE_PX, math.ceil(round(length_px * scale) / STRIDE_PX) * STRIDE_PX)


def full_frame(frame_hw: tuple[int, int], image_size_px: int) -> Region:
    """The whole frame, its longer side scaled to ``image_size_px``, the other padded to a multiple of 32.

    A 1280x720 frame gives a 640x384 input rather than 640x640: the same
    scale as a square letterbox, 40 % fewer pixels to run the model on.
    """
    height, width = frame_hw
    scale = image_size_px / max(height, width)
    return Region(0, 0, width, height, (_input_side(height, scale), _input_side(width, scale)), True)


def crop_around(
    frame_hw: tuple[int, int], centre_px: tuple[float, float], image_size_px: int, crop_size_px: int
) -> Region:
    """A window centred on ``centre_px`` (shifted inside the frame) that fills ``crop_size_px`` of model input.

    The scale is the full frame's (:func:`full_frame`), so the window covers
    ``crop_size_px / scale`` frame pixels a side (640 at 1280x720 for 320),
    clipped to the frame.
    """
    height, width = frame_hw
    scale = image_size_px / max(height, width)
    side_px = crop_size_px / scale
    spans = []
    for centre, length in ((centre_px[0], width), (centre_px[1], height)):
        span = min(length, round(side_px))
        start = min(max(0, round(centre - span / 2)), length - span)
        spans.append((start, start + span))
    (x0, x1), (y0, y1) = spans
    return Region(x0, y0, x1, y1, (_input_side(y1 - y0, scale), _input_side(x1 - x0, scale)), False)


def join_crop(
    crop: Region, fresh: Sequence[Detection], full: Sequence[Detection], frame_hw: tuple[int, int], iou_threshold: float
) -> tuple[Detection, ...]:
    """The boxes after a crop pass: the crop's, and those of the last full pass that the crop did not see again.

    The crop's boxes are the object's whole extent only when they do not
    reach an inner edge of the crop. So: a full-pass box inside the crop is
    dropped (the crop looked there again: the object moved or went), and so
    is one that a whole fresh box of its class overlaps by ``iou_threshold``
    (the same object, moved); a fresh box cut by an inner edge that overlaps
    a kept full-pass box of its class is dropped, that box being the whole
    object (whose centre gives its depth).
    """
    carried = [d for d in full if not crop.holds(d.box_px)]
    cut = [crop.cuts(f.box_px, frame_hw) for f in fresh]
    whole = [f for f, is_cut in zip(fresh, cut, strict=True) if not is_cut]
    kept_full = [
        d
        for d in carried
        if not any(f.class_name == d.class_name and box_iou(f.box_px, d.box_px) >= iou_threshold for f in whole)
    ]
    kept_fresh = [
        f
        for f, is_cut in zip(fresh, cut, strict=True)
        if not is_cut
        or not any(d.class_name == f.class_name and _intersection(d.box_px, f.box_px) > 0.0 for d in kept_full)
    ]
    return (*kept_fresh, *kept_full)
