"""Occluder detection before and after the resized passes, on the shared photos: the same boxes, and their IoU.

Before: ultralytics' own ``predict`` on the shipped ``.tflite`` at its fixed
square input (what the detector ran until issue 24). After: the
:class:`~laif.services.perception.occluders.OccluderDetector` of today, a
full-frame pass, and crop passes joined with it the way the service's
:class:`~laif.services.perception.occluders.CropSchedule` does, one crop
centred on each box found before and one on the photo's centre. Boxes are
matched by class, greedily by IoU. A box found on one side only counts as
marginal when its score is within ``SCORE_MARGIN`` of the confidence
threshold (it may flip with any change of input). The timing compares the
three passes on one 1280x720 frame, interleaved. Used by ``laif bench
perception`` and ``tests/integration/services/perception/test_models.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from laif.services.perception.detections import box_iou
from laif.services.perception.occluders import CropSchedule, OccluderDetector, OccluderSettings

PHOTOS = ("object_detection_test_image.jpg", "dog.jpg", "hand_landmarker_test_image.jpg", "hand_thumb_up.jpg")
SCORE_MARGIN = 0.05
MATCH_IOU = 0.3  # below this two boxes of a class are different objects


@dataclass(frozen=True)
class Found:
    box_px: tuple[float, float, float, float]
    class_name: str
    score: float

    def label(self) -> str:
        return f"{self.class_name} {self.score:.2f}"


class Before:
    """The detection as it was: ultralytics' ``predict`` at the square ``image_size`` of the settings."""

    def __init__(self, detector: OccluderDetector) -> None:
        from ultralytics import YOLO

        self.settings, self.detector = detector.settings, detector
        self.model: Any = YOLO(str(self.settings.model_path), task="detect")

    def find(self, bgr: np.ndarray) -> list[Found]:
        s = self.settings
        result = self.model.predict(
            bgr,
            imgsz=s.image_size,
            conf=s.confidence,
            iou=s.iou,
            classes=self.detector.class_ids,
            max_det=s.max_detections,
            device=s.device,
            verbose=False,
        )[0]
        return [
            Found(tuple(float(v) for v in box), self.detector.names[int(cls)], float(score))
            for box, cls, score in zip(
                result.boxes.xyxy.cpu().numpy(),
                result.boxes.cls.cpu().numpy(),
                result.boxes.conf.cpu().numpy(),
                strict=True,
            )
        ]


def compare(before: list[Found], after: list[Found], confidence: float) -> dict[str, Any]:
    """Matched boxes (same class, greedy by IoU), their IoU, and the boxes found on one side only."""
    pairs = sorted(
        (
            (box_iou(b.box_px, a.box_px), i, j)
            for i, b in enumerate(before)
            for j, a in enumerate(after)
            if b.class_name == a.class_name
        ),
        reverse=True,
    )
    matched: dict[int, tuple[int, float]] = {}
    taken: set[int] = set()
    for iou, i, j in pairs:
        if iou >= MATCH_IOU and i not in matched and j not in taken:
            matched[i] = (j, iou)
            taken.add(j)
    missing = [b for i, b in enumerate(before) if i not in matched]
    extra = [a for j, a in enumerate(after) if j not in taken]
    ious = [iou for _, iou in matched.values()]

    def marginal(found: Found) -> bool:
        return found.score < confidence + SCORE_MARGIN

    return {
        "boxes_before": len(before),
        "boxes_after": len(after),
        "matched": len(matched),
        "iou_min": min(ious) if ious else None,
        "iou_mean": float(np.mean(ious)) if ious else None,
        "missing": [b.label() for b in missing],
        "extra": [a.label() for a in extra],
        "unmatched_not_marginal": sum(not marginal(f) for f in (*missing, *extra)),
    }


def _after(
    detector: OccluderDetector, bgr: np.ndarray, focus_px: tuple[float, float] | None, schedule: CropSchedule
) -> list[Found]:
    """One pass as the service's schedule runs it: full-frame with no focus, else a crop joined with the full pass."""
    frame_hw = bgr.shape[:2]
    stamp_ns = 0 if focus_px is None else 1  # a crop 1 ns after the full pass: never due for another
    region = schedule.region(frame_hw, focus_px, stamp_ns)
    joined = schedule.join(region, detector.detect(bgr, None, stamp_ns, region), frame_hw)
    return [Found(d.box_px, d.class_name, d.score) for d in joined.detections]


def photo_quality(detector: OccluderDetector, before: Before, bgr: np.ndarray) -> dict[str, Any]:
    """The full-frame pass and the crop passes of one photo against the detection before."""
    reference = before.find(bgr)
    schedule = CropSchedule(detector.settings)
    full = compare(reference, _after(detector, bgr, None, schedule), detector.settings.confidence)
    height, width = bgr.shape[:2]
    focus = [(width / 2, height / 2)] + [
        ((f.box_px[0] + f.box_px[2]) / 2, (f.box_px[1] + f.box_px[3]) / 2) for f in reference
    ]
    crops = [
        compare(reference, _after(detector, bgr, point, schedule), detector.settings.confidence) for point in focus
    ]
    crop_ious = [c["iou_min"] for c in crops if c["iou_min"] is not None]
    return {
        "boxes_before": full["boxes_before"],
        "boxes_full": full["boxes_after"],
        "matched_full": full["matched"],
        "iou_full_min": full["iou_min"],
        "iou_full_mean": full["iou_mean"],
        "missing_full": full["missing"],
        "extra_full": full["extra"],
        "crops": len(crops),
        "iou_crop_min": min(crop_ious) if crop_ious else None,
        "missing_crop": sorted({label for c in crops for label in c["missing"]}),
        "extra_crop": sorted({label for c in crops for label in c["extra"]}),
        "unmatched_not_marginal": full["unmatched_not_marginal"] + sum(c["unmatched_not_marginal"] for c in crops),
    }


def pass_times_ms(detector: OccluderDetector, before: Before, bgr: np.ndarray, repeats: int) -> dict[str, float]:
    """Median ms of the detection before, a full-frame pass and a crop pass on ``bgr``, interleaved."""
    schedule = CropSchedule(detector.settings)
    height, width = bgr.shape[:2]
    runs: dict[str, list[float]] = {"before": [], "full": [], "crop": []}
    steps = {
        "before": lambda: before.find(bgr),
        "full": lambda: _after(detector, bgr, None, schedule),
        "crop": lambda: _after(detector, bgr, (width / 2, height / 2), schedule),
    }
    for _ in range(repeats + 1):  # the first round warms up (the crop's graph is built on first use)
        for name, step in steps.items():
            started = time.perf_counter()
            step()
            runs[name].append((time.perf_counter() - started) * 1e3)
    return {name: float(np.median(times[1:])) for name, times in runs.items()}


def run(media: Path, model_path: Path, frame: np.ndarray, repeats: int = 10) -> dict[str, Any]:
    """The pass times on ``frame`` and the figures of every photo (``detection_photos``, one object per photo)."""
    import cv2

    from laif.services.perception.depth import DepthSettings

    detector = OccluderDetector(OccluderSettings(model_path=model_path), DepthSettings())
    before = Before(detector)
    photos = {name: photo_quality(detector, before, cv2.imread(str(media / name))) for name in PHOTOS}
    ious = [v for p in photos.values() for v in (p["iou_full_min"], p["iou_crop_min"]) if v is not None]
    times = pass_times_ms(detector, before, frame, repeats)
    return {
        "detect_ms_before": times["before"],
        "detect_ms_full": times["full"],
        "detect_ms_crop": times["crop"],
        "detection_iou_min": min(ious) if ious else None,
        "detection_unmatched_not_marginal": sum(p["unmatched_not_marginal"] for p in photos.values()),
        "detection_photos": photos,
    }
