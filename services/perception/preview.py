"""Annotated frames (drawn with OpenCV, never with ultralytics' plotting) and the JPEG preview message."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from laif.common.messages import CompressedImage
from laif.services.perception.pipeline import FrameResult
from laif.services.perception.sources.base import Frame

HAND_CONNECTIONS = (
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 4),
    (0, 5),
    (5, 6),
    (6, 7),
    (7, 8),
    (5, 9),
    (9, 10),
    (10, 11),
    (11, 12),
    (9, 13),
    (13, 14),
    (14, 15),
    (15, 16),
    (13, 17),
    (0, 17),
    (17, 18),
    (18, 19),
    (19, 20),
)
GREEN, RED, YELLOW, WHITE, GREY = (0, 200, 0), (0, 0, 255), (0, 220, 255), (255, 255, 255), (160, 160, 160)


class PreviewSettings(BaseModel):
    """The optional annotated JPEG preview (key ``.../perception/<camera>/preview``), off by default."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = False
    rate_hz: float = Field(default=2.0, gt=0.0, le=30.0)
    max_width_px: int = Field(default=640, ge=64)
    jpeg_quality: int = Field(default=70, ge=10, le=100)


def annotate(frame: Frame, result: FrameResult) -> NDArray[np.uint8]:
    """A copy of the frame (a blank canvas for the simulated camera) with boxes, hands and the fingertip."""
    import cv2

    intr = frame.intrinsics
    image = frame.bgr.copy() if frame.bgr is not None else np.zeros((intr.height_px, intr.width_px, 3), np.uint8)
    scale = max(1.0, image.shape[1] / 640.0)
    thick = max(1, int(round(2 * scale)))
    obs = result.observation
    u_raw, v_raw = result.raw_pixel_px if result.raw_pixel_px is not None else (float("nan"), float("nan"))
    for d in result.detections:
        x0, y0, x1, y1 = (int(round(c)) for c in d.box_px)
        inside = x0 <= u_raw <= x1 and y0 <= v_raw <= y1
        colour = RED if inside and obs.occluded else YELLOW
        cv2.rectangle(image, (x0, y0), (x1, y1), colour, thick)
        depth = f" {d.depth_m:.2f}m" if d.depth_m is not None else ""
        cv2.putText(
            image,
            f"{d.class_name} {d.score:.2f}{depth}",
            (x0, max(12, y0 - 4)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45 * scale,
            colour,
            max(1, thick // 2),
            cv2.LINE_AA,
        )
    for hand in result.hands:
        colour = GREEN if hand is result.chosen else GREY
        points = hand.landmarks_px.round().astype(int)
        for a, b in HAND_CONNECTIONS:
            cv2.line(image, tuple(points[a]), tuple(points[b]), colour, max(1, thick // 2), cv2.LINE_AA)
    if result.raw_pixel_px is not None:
        centre = (int(round(u_raw)), int(round(v_raw)))
        colour = RED if obs.occluded else GREEN
        cv2.circle(image, centre, int(6 * scale), colour, -1, cv2.LINE_AA)
        depth = f"{obs.depth_m:.3f} m" if obs.depth_m is not None else "no depth"
        label = f"{obs.handedness or ''} {obs.hand_score:.2f} {depth}{' OCCLUDED' if obs.occluded else ''}".strip()
        cv2.putText(
            image,
            label,
            (centre[0] + 10, centre[1] - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.55 * scale,
            WHITE,
            max(1, thick // 2),
            cv2.LINE_AA,
        )
    else:
        cv2.putText(
            image,
            "no hand",
            (10, int(24 * scale)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.6 * scale,
            WHITE,
            max(1, thick // 2),
            cv2.LINE_AA,
        )
    return image


def encode_jpeg(image: NDArray[np.uint8], quality: int = 80, max_width_px: int | None = None) -> bytes:
    import cv2

    if max_width_px is not None and image.shape[1] > max_width_px:
        height = int(round(image.shape[0] * max_width_px / image.shape[1]))
        image = cv2.resize(image, (max_width_px, height), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()


class Previewer:
    """Publishes an annotated JPEG of at most ``rate_hz`` frames a second."""

    def __init__(self, settings: PreviewSettings, publisher: Any, camera: str, frame_id: str) -> None:
        self.settings = settings
        self.publisher = publisher
        self.camera = camera
        self.frame_id = frame_id
        self._next = 0.0
        self.sent = 0

    def offer(self, frame: Frame, result: FrameResult) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + 1.0 / self.settings.rate_hz
        data = encode_jpeg(annotate(frame, result), self.settings.jpeg_quality, self.settings.max_width_px)
        self.publisher.put(CompressedImage.from_bytes(frame.stamp_ns, data, "jpeg", self.frame_id, self.camera))
        self.sent += 1
