"""The per-frame processing shared by the service and ``laif perception detect``.

For every frame: the fingertip (MediaPipe landmark 8 of the chosen hand, or
the simulated camera's pixel), its depth (robust window), undistortion,
back-projection to the camera frame, the occluder boxes (newest detections),
the occlusion rule of :mod:`laif.common.occlusion`, and the
:class:`~laif.common.messages.FingertipObservation`. A missing or invalid
depth is reported as missing: ``depth_m`` and ``point_camera_m`` None, the
viewing ray given.

Pixels: the hand landmarker, the detector and the depth image all work on
the raw (distorted) image, so the depth reads and the occlusion rule use raw
pixels; the published pixel and boxes are undistorted (the pinhole model
that the ray, the point and the fusion's covariance use).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from laif.common.messages import CameraNoise, FingertipObservation, OccluderBox
from laif.common.observation import seen_fingertip
from laif.common.occlusion import is_occluded
from laif.services.perception.camera import undistort_box, undistort_pixels
from laif.services.perception.depth import DepthSettings, depth_in_range, robust_depth
from laif.services.perception.detections import Detection
from laif.services.perception.hands import HandCandidate, HandDetector, HandSelector, HandSettings
from laif.services.perception.occluders import (
    BackgroundOccluders,
    CropSchedule,
    InlineOccluders,
    OccluderDetector,
    OccluderSettings,
    OccluderStage,
)
from laif.services.perception.sources.base import Frame


@dataclass(frozen=True)
class FrameResult:
    """A processed frame: the observation and what was found on the way (for drawing and printing)."""

    observation: FingertipObservation
    hands: tuple[HandCandidate, ...]
    chosen: HandCandidate | None
    raw_pixel_px: tuple[float, float] | None
    detections: tuple[Detection, ...]
    processing_s: float


class FramePipeline:
    """Fingertip and occluder stages turning frames into observations (``hands``/``occluders`` None: skipped).

    Build it with :meth:`create`; the simulated source's frames carry their
    own fingertip and boxes and need neither model.
    """

    def __init__(
        self,
        camera: str,
        frame_id: str,
        hand: HandSettings,
        depth: DepthSettings,
        occluder_max_age_s: float,
        hands: HandDetector | None = None,
        occluders: OccluderStage | None = None,
        noise: CameraNoise | None = None,
    ) -> None:
        self.camera = camera
        self.frame_id = frame_id
        self.noise = noise
        self.depth = depth
        self.occluder_max_age_s = occluder_max_age_s
        self.hands = hands
        self.occluders = occluders
        self.selector = HandSelector(hand)
        self.seq = 0
        self.stale_boxes = 0

    @classmethod
    def create(
        cls,
        camera: str,
        frame_id: str,
        hand: HandSettings,
        occluders: OccluderSettings,
        depth: DepthSettings,
        simulated: bool = False,
        background_occluders: bool = True,
        running_mode: Literal["video", "image"] | None = None,
        noise: CameraNoise | None = None,
    ) -> FramePipeline:
        """Load the models the frames need (raises :class:`~laif.common.errors.ModelFileError` at once);
        ``noise``: the camera's identified noise, which every observation carries."""
        if simulated:
            return cls(camera, frame_id, hand, depth, occluders.max_age_s, noise=noise)
        hands = HandDetector(hand, running_mode)
        try:
            detector = OccluderDetector(occluders, depth) if occluders.enabled else None
        except BaseException:
            hands.close()
            raise
        stage: OccluderStage | None = None
        if detector is not None:
            stage = (
                BackgroundOccluders(detector, occluders.rate_hz, CropSchedule(occluders))
                if background_occluders
                else InlineOccluders(detector)
            )
        return cls(camera, frame_id, hand, depth, occluders.max_age_s, hands, stage, noise)

    def close(self) -> None:
        if self.occluders is not None:
            self.occluders.close()
        if self.hands is not None:
            self.hands.close()

    def _fingertip(
        self, frame: Frame
    ) -> tuple[tuple[HandCandidate, ...], HandCandidate | None, tuple[float, float] | None, float | None]:
        """(hands, chosen hand, raw fingertip pixel, valid depth or None)."""
        if frame.simulated is not None:
            pixel = frame.simulated.pixel_uv_px
            depth = depth_in_range(frame.simulated.depth_m, self.depth) if pixel is not None else None
            return (), None, pixel, depth
        if self.hands is None or frame.bgr is None:
            raise ValueError("this pipeline has no hand detector (built for the simulated camera)")
        hands = tuple(self.hands.detect(frame.bgr, frame.stamp_ns))
        chosen = self.selector.choose(list(hands), frame.stamp_ns)
        if chosen is None:
            return hands, None, None, None
        u, v = chosen.pixel_px
        return hands, chosen, chosen.pixel_px, robust_depth(frame.depth_m, u, v, self.depth)

    def _boxes(
        self, frame: Frame, fingertip_px: tuple[float, float] | None
    ) -> tuple[tuple[Detection, ...], float | None]:
        """Newest detections usable at this frame's capture and their age (s); crops go around ``fingertip_px``."""
        if frame.simulated is not None:
            return tuple(
                Detection((b.x_min, b.y_min, b.x_max, b.y_max), "sphere", 1.0, b.depth_m) for b in frame.simulated.boxes
            ), 0.0
        if self.occluders is None:
            return (), None
        self.occluders.submit(frame, fingertip_px)
        latest = self.occluders.latest()
        if latest is None:
            return (), None
        age_s = max(0.0, (frame.stamp_ns - latest.stamp_ns) * 1e-9)
        if age_s > self.occluder_max_age_s:
            self.stale_boxes += 1
            return (), None
        return latest.detections, age_s

    def process(self, frame: Frame) -> FrameResult:
        started = time.perf_counter()
        hands, chosen, raw_pixel, depth = self._fingertip(frame)
        detections, age_s = self._boxes(frame, raw_pixel)
        intrinsics = frame.intrinsics
        boxes = []
        for d in detections:
            x0, y0, x1, y1 = undistort_box(d.box_px, intrinsics)
            boxes.append(
                OccluderBox(
                    x_min_px=x0,
                    y_min_px=y0,
                    x_max_px=x1,
                    y_max_px=y1,
                    class_name=d.class_name[:64],
                    score=d.score,
                    depth_m=d.depth_m,
                )
            )
        common = {
            "stamp_ns": frame.stamp_ns,
            "frame_id": self.frame_id,
            "camera": self.camera,
            "seq": self.seq,
            "occluder_boxes": boxes,
            "occluder_age_s": age_s,
            "intrinsics": intrinsics,
            "noise": self.noise,
        }
        if raw_pixel is None:
            observation = FingertipObservation(hand_detected=False, **common)
        else:
            ((u, v),) = undistort_pixels([raw_pixel], intrinsics)
            observation = seen_fingertip(
                (float(u), float(v)),
                depth,
                hand_score=chosen.score if chosen is not None else 1.0,
                handedness=chosen.handedness if chosen is not None else None,
                occluded=is_occluded(raw_pixel[0], raw_pixel[1], depth, [d.rule_box() for d in detections]),
                **common,
            )
        self.seq += 1
        return FrameResult(observation, hands, chosen, raw_pixel, detections, time.perf_counter() - started)
