"""Occluder boxes from ultralytics YOLO, on the frame loop or on their own schedule in a thread.

The detector never stalls the fingertip stream: :class:`BackgroundOccluders`
keeps only the newest submitted frame and detects at most ``rate_hz`` times a
second in its own thread; every observation then carries the newest boxes and
their age. :class:`InlineOccluders` detects on every submitted frame (the
``detect`` command). Box depths are read at the box centre with the same
robust window as the fingertip's, from the frame the detector ran on.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from laif.common.errors import ModelFileError, SettingsError
from laif.common.occlusion import Box
from laif.services.perception.depth import DepthSettings, robust_depth
from laif.services.perception.models import default_model_path, read_model_file
from laif.services.perception.sources.base import Frame
from laif.services.perception.stats import RateMeter

MODEL_SETTING = "perception.occluders.model_path"
logger = logging.getLogger("laif.perception.occluders")


class OccluderSettings(BaseModel):
    """The occluder detector (ultralytics YOLO) and its schedule.

    ``classes`` None means every class of the model except ``exclude_classes``
    (the reference: every COCO class but ``person``, the demonstrator).
    Boxes older than ``max_age_s`` at a frame's capture are not used.
    """

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    model_path: Path | None = Field(default_factory=lambda: default_model_path("yolov8n_int8.tflite"),
                                    description="YOLO weights (.tflite, .pt, .onnx...; default $LAIF_MODELS/...).")
    classes: list[str] | None = None
    exclude_classes: list[str] = Field(default_factory=lambda: ["person"])
    confidence: float = Field(default=0.3, ge=0.0, le=1.0)
    iou: float = Field(default=0.5, gt=0.0, le=1.0)
    image_size: int = Field(default=640, ge=32, le=4096)
    rate_hz: float = Field(default=10.0, gt=0.0, le=1000.0)
    max_age_s: float = Field(default=1.0, gt=0.0)
    max_detections: int = Field(default=50, ge=1, le=100)
    device: str = "cpu"
    torch_threads: int = Field(default=1, ge=1, description="torch intra-op threads (pre/post-processing).")


@dataclass(frozen=True)
class Detection:
    """One detected object in raw (distorted) image pixels, with the depth at its box centre (None: missing)."""

    box_px: tuple[float, float, float, float]
    class_name: str
    score: float
    depth_m: float | None

    def rule_box(self) -> Box:
        return Box(*self.box_px, self.depth_m)


@dataclass(frozen=True)
class DetectionSet:
    """The detections of the frame captured at ``stamp_ns``."""

    stamp_ns: int
    detections: tuple[Detection, ...]


def _quiet_ultralytics() -> None:
    # Before ultralytics is imported: no network checks, no pip auto-install, no banner per call.
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    os.environ.setdefault("YOLO_VERBOSE", "false")


class OccluderDetector:
    """ultralytics YOLO with the configured classes, thresholds and image size (loaded and warmed up at start)."""

    def __init__(self, settings: OccluderSettings, depth: DepthSettings) -> None:
        self.settings = settings
        self.depth = depth
        read_model_file(settings.model_path, MODEL_SETTING, "YOLO model")  # exists and is readable
        _quiet_ultralytics()
        import torch
        from ultralytics import YOLO

        if settings.device == "cpu":
            torch.set_num_threads(settings.torch_threads)
        try:
            self._model: Any = YOLO(str(settings.model_path), task="detect")
            # The backend loads at the first call: do it now so a bad file fails at start, not mid-run.
            self._model.predict(np.zeros((64, 64, 3), dtype=np.uint8), imgsz=settings.image_size,
                                device=settings.device, verbose=False)
        except Exception as exc:
            raise ModelFileError(f"setting {MODEL_SETTING} = '{settings.model_path}': cannot load the YOLO model: "
                                 f"{type(exc).__name__}: {exc}") from None
        self.names: dict[int, str] = {int(k): str(v) for k, v in self._model.names.items()}
        self.class_ids = self._class_ids()

    def _class_ids(self) -> list[int]:
        by_name = {name: index for index, name in self.names.items()}
        checked = (("classes", self.settings.classes or []), ("exclude_classes", self.settings.exclude_classes))
        for setting, names in checked:
            unknown = [n for n in names if n not in by_name]
            if unknown:
                raise SettingsError(f"setting perception.occluders.{setting}: unknown class(es) {unknown}; "
                                    f"the model knows {sorted(by_name)}")
        wanted = self.settings.classes if self.settings.classes is not None else list(by_name)
        return sorted(by_name[n] for n in wanted if n not in self.settings.exclude_classes)

    def detect(self, bgr: NDArray[np.uint8], depth_m: NDArray[np.float32] | None, stamp_ns: int) -> DetectionSet:
        if not self.class_ids:
            return DetectionSet(stamp_ns, ())
        s = self.settings
        result = self._model.predict(bgr, imgsz=s.image_size, conf=s.confidence, iou=s.iou, classes=self.class_ids,
                                     max_det=s.max_detections, device=s.device, verbose=False)[0]
        boxes = result.boxes
        found = [((float(x0), float(y0), float(x1), float(y1)), self.names[int(cls)], float(score))
                 for (x0, y0, x1, y1), score, cls in zip(boxes.xyxy.cpu().numpy(), boxes.conf.cpu().numpy(),
                                                         boxes.cls.cpu().numpy(), strict=True)]
        return DetectionSet(stamp_ns, with_depths(found, depth_m, self.depth))


def with_depths(found: list[tuple[tuple[float, float, float, float], str, float]],
                depth_m: NDArray[np.float32] | None, depth: DepthSettings) -> tuple[Detection, ...]:
    """Detections ``(box, class, score)`` with the depth read at each box centre (robust window)."""
    return tuple(
        Detection(box, name, min(1.0, max(0.0, score)),
                  robust_depth(depth_m, 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3]), depth))
        for box, name, score in found
    )


class OccluderStage(ABC):
    """Feeds frames to a detector and hands out the newest detections."""

    def __init__(self, detector: OccluderDetector) -> None:
        self.detector = detector
        self.runs = 0
        self.rate = RateMeter()
        self.durations_s: deque[float] = deque(maxlen=200)

    def _detect(self, frame: Frame) -> DetectionSet:
        assert frame.bgr is not None
        started = time.perf_counter()
        detections = self.detector.detect(frame.bgr, frame.depth_m, frame.stamp_ns)
        self.durations_s.append(time.perf_counter() - started)
        self.runs += 1
        self.rate.tick()
        return detections

    @abstractmethod
    def submit(self, frame: Frame) -> None:
        """Offer a frame (the stage decides whether and when it is detected)."""

    @abstractmethod
    def latest(self) -> DetectionSet | None:
        """The newest detections, None before the first."""

    def close(self) -> None:
        """Stop any thread."""


class InlineOccluders(OccluderStage):
    """Detects on every submitted frame, in the caller's thread."""

    def __init__(self, detector: OccluderDetector) -> None:
        super().__init__(detector)
        self._latest: DetectionSet | None = None

    def submit(self, frame: Frame) -> None:
        self._latest = self._detect(frame)

    def latest(self) -> DetectionSet | None:
        return self._latest


class BackgroundOccluders(OccluderStage):
    """Detects the newest submitted frame in its own thread at ``rate_hz`` (fewer when detection takes longer)."""

    def __init__(self, detector: OccluderDetector, rate_hz: float) -> None:
        super().__init__(detector)
        self._period_s = 1.0 / rate_hz
        self._condition = threading.Condition()
        self._pending: Frame | None = None
        self._latest: DetectionSet | None = None
        self._closing = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="perception-occluders", daemon=True)
        self._thread.start()

    def submit(self, frame: Frame) -> None:
        with self._condition:
            self._pending = frame
            self._condition.notify()

    def latest(self) -> DetectionSet | None:
        if self.error is not None:
            raise RuntimeError(f"the occluder detector failed: {self.error}") from self.error
        with self._condition:
            return self._latest

    def _loop(self) -> None:
        next_start = time.monotonic()
        while True:
            with self._condition:
                # Wait for the schedule, then for a frame; keep only the newest one.
                self._condition.wait_for(lambda: self._closing, timeout=max(0.0, next_start - time.monotonic()))
                self._condition.wait_for(lambda: self._closing or self._pending is not None)
                if self._closing:
                    return
                frame, self._pending = self._pending, None
            # A fixed-rate schedule: a late detection is made up by the next one (at most one period behind).
            next_start = max(next_start + self._period_s, time.monotonic() - self._period_s)
            try:
                detections = self._detect(frame)
            except Exception as exc:  # reported to the frame loop by latest()
                logger.exception("occluder detection failed")
                self.error = exc
                return
            with self._condition:
                self._latest = detections

    def close(self) -> None:
        with self._condition:
            self._closing = True
            self._condition.notify_all()
        self._thread.join(timeout=5.0)
