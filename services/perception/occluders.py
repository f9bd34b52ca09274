"""Occluder boxes from YOLO, on the frame loop or on their own schedule in a thread.

The detector never stalls the fingertip stream: :class:`BackgroundOccluders`
keeps only the newest submitted frame and detects at most ``rate_hz`` times a
second in its own thread; every observation then carries the newest boxes and
their age. Between full-frame passes (at least every ``full_frame_period_s``)
it detects on a crop around the fingertip, the only place where a box can
hide it, and keeps the boxes of the last full pass that the crop does not
see again (:mod:`.detections`). :class:`InlineOccluders` detects every
submitted frame in full (the ``detect`` command, whose frames may be
unrelated photos). Box depths are read at the box centre with the same
robust window as the fingertip's, from the frame the detector ran on.

A ``.tflite`` export runs through LiteRT at the size each pass needs
(:mod:`.yolo_litert`); other weights, or a ``.tflite`` that cannot be
resized, through ultralytics' ``predict``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from laif.common.errors import ModelFileError, SettingsError
from laif.services.perception.depth import DepthSettings
from laif.services.perception.detections import (
    STRIDE_PX,
    DetectionSet,
    Region,
    crop_around,
    full_frame,
    join_crop,
    with_depths,
)
from laif.services.perception.models import default_model_path, read_model_file, require_perception_extra
from laif.services.perception.sources.base import Frame
from laif.services.perception.stats import RateMeter

MODEL_SETTING = "perception.occluders.model_path"
logger = logging.getLogger("laif.perception.occluders")


class OccluderSettings(BaseModel):
    """The occluder detector (YOLO) and its schedule.

    ``classes`` None means every class of the model except ``exclude_classes``
    (the reference: every COCO class but ``person``, the demonstrator).
    Boxes older than ``max_age_s`` at a frame's capture are not used.
    """

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    model_path: Path | None = Field(
        default_factory=lambda: default_model_path("yolov8n_int8.tflite"),
        description="YOLO weights (.tflite, .pt, .onnx...; default $LAIF_MODELS/...).",
    )
    classes: list[str] | None = None
    exclude_classes: list[str] = Field(default_factory=lambda: ["person"])
    confidence: float = Field(default=0.3, ge=0.0, le=1.0)
    iou: float = Field(default=0.5, gt=0.0, le=1.0)
    image_size: int = Field(
        default=640,
        ge=32,
        le=4096,
        description=(
            "Model input of a full-frame pass, in pixels: the frame's longer side is scaled to it, the other side "
            "padded to a multiple of 32 (1280x720 runs at 640x384)."
        ),
    )
    rate_hz: float = Field(default=15.0, gt=0.0, le=1000.0)
    max_age_s: float = Field(default=1.0, gt=0.0)
    crop_size_px: int = Field(
        default=320,
        ge=0,
        description=(
            "Side of the crop around the fingertip that the passes between full-frame ones detect on, in model-input "
            "pixels at the full frame's scale (320: 640 frame pixels at 1280x720); a multiple of 32, smaller than "
            "image_size. 0: every pass is full-frame."
        ),
    )
    full_frame_period_s: float = Field(
        default=0.5,
        gt=0.0,
        description=(
            "Longest time between full-frame passes, which find the objects away from the hand (the crops carry "
            "their boxes over); shorter than max_age_s."
        ),
    )
    max_detections: int = Field(default=50, ge=1, le=100)
    device: str = "cpu"
    torch_threads: int = Field(default=1, ge=1, description="torch intra-op threads (pre/post-processing).")

    @field_validator("crop_size_px")
    @classmethod
    def _crop_fits(cls, value: int, info: ValidationInfo) -> int:
        if value == 0:
            return value
        if value % STRIDE_PX:
            raise ValueError(f"must be a multiple of {STRIDE_PX} (the model's stride)")
        image_size = info.data.get("image_size")
        if image_size is not None and value >= image_size:
            raise ValueError(
                f"must be smaller than image_size ({image_size}): a larger crop saves nothing (0 turns crops off)"
            )
        return value

    @field_validator("full_frame_period_s")
    @classmethod
    def _before_stale(cls, value: float, info: ValidationInfo) -> float:
        max_age_s = info.data.get("max_age_s")
        if max_age_s is not None and value >= max_age_s:
            raise ValueError(
                f"must be shorter than max_age_s ({max_age_s}): the boxes a crop carries over from "
                "the last full-frame pass would be dropped as stale"
            )
        return value


def _quiet_ultralytics() -> None:
    # Before ultralytics is imported: no network checks, no pip auto-install, no banner per call.
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_AUTOINSTALL", "false")
    os.environ.setdefault("YOLO_VERBOSE", "false")


class YoloBackend(Protocol):
    """Runs the model on an image at a given input size, with the configured thresholds and classes."""

    def predict(
        self, bgr: NDArray[np.uint8], input_hw: tuple[int, int]
    ) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float32]]:
        """Boxes ``(n, 4)`` (``x_min, y_min, x_max, y_max`` in the pixels of the ``(h, w, 3)`` image ``bgr``),
        class ids ``(n,)`` and scores ``(n,)``, the image letterboxed into ``input_hw`` ``(height, width)``."""


class UltralyticsYolo:
    """ultralytics' ``predict`` at the requested input (a fixed-size export runs at its own size instead)."""

    def __init__(self, model: Any, settings: OccluderSettings, class_ids: list[int]) -> None:
        self._model, self._settings, self._class_ids = model, settings, class_ids

    def predict(
        self, bgr: NDArray[np.uint8], input_hw: tuple[int, int]
    ) -> tuple[NDArray[np.float32], NDArray[np.int64], NDArray[np.float32]]:
        s = self._settings
        boxes = self._model.predict(
            bgr,
            imgsz=list(input_hw),
            conf=s.confidence,
            iou=s.iou,
            classes=self._class_ids,
            max_det=s.max_detections,
            device=s.device,
            verbose=False,
        )[0].boxes
        return boxes.xyxy.cpu().numpy(), boxes.cls.cpu().numpy().astype(np.int64), boxes.conf.cpu().numpy()


class OccluderDetector:
    """YOLO with the configured classes and thresholds, on the whole frame or a region (loaded and checked at start)."""

    def __init__(self, settings: OccluderSettings, depth: DepthSettings) -> None:
        self.settings = settings
        self.depth = depth
        _quiet_ultralytics()
        require_perception_extra("the occluder detector (YOLO)", "torch", "ultralytics")
        weights = read_model_file(settings.model_path, MODEL_SETTING, "YOLO model")  # exists and is readable
        import torch
        from ultralytics import YOLO
        from ultralytics.utils import NUM_THREADS

        if settings.device == "cpu":
            torch.set_num_threads(settings.torch_threads)
        try:
            model: Any = YOLO(str(settings.model_path), task="detect")
            # The backend loads at the first call: do it now so a bad file fails at start, not mid-run.
            model.predict(
                np.zeros((64, 64, 3), dtype=np.uint8), imgsz=settings.image_size, device=settings.device, verbose=False
            )
        except Exception as exc:  # noqa: BLE001 - ultralytics and torch raise many types for a bad file
            raise ModelFileError(
                f"setting {MODEL_SETTING} = '{settings.model_path}': cannot load the YOLO model: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        self.names: dict[int, str] = {int(k): str(v) for k, v in model.names.items()}
        self.class_ids = self._class_ids()
        self.backend: YoloBackend = UltralyticsYolo(model, settings, self.class_ids)
        if Path(str(settings.model_path)).suffix.lower() == ".tflite" and settings.device == "cpu":
            from laif.services.perception.yolo_litert import GraphNotResizable, LiteRTYolo

            try:  # the same interpreter threads as ultralytics' own LiteRT backend
                self.backend = LiteRTYolo(weights, len(self.names), settings, self.class_ids, NUM_THREADS)
            except GraphNotResizable as exc:
                logger.warning(
                    "%s = '%s' runs at its fixed input size through ultralytics: %s",
                    MODEL_SETTING,
                    settings.model_path,
                    exc,
                )

    def _class_ids(self) -> list[int]:
        by_name = {name: index for index, name in self.names.items()}
        checked = (("classes", self.settings.classes or []), ("exclude_classes", self.settings.exclude_classes))
        for setting, names in checked:
            unknown = [n for n in names if n not in by_name]
            if unknown:
                raise SettingsError(
                    f"setting perception.occluders.{setting}: unknown class(es) {unknown}; "
                    f"the model knows {sorted(by_name)}"
                )
        wanted = self.settings.classes if self.settings.classes is not None else list(by_name)
        return sorted(by_name[n] for n in wanted if n not in self.settings.exclude_classes)

    def detect(
        self, bgr: NDArray[np.uint8], depth_m: NDArray[np.float32] | None, stamp_ns: int, region: Region | None = None
    ) -> DetectionSet:
        """The objects in a region of a frame.

        Parameters
        ----------
        bgr : ndarray, shape (h, w, 3), uint8
            The frame.
        depth_m : ndarray, shape (h, w), float32, or None
            Its aligned depth image (metres), read at each box centre; None: the depths are missing.
        stamp_ns
            The frame's capture stamp.
        region
            Where to look and at what model input (None: the whole frame, :func:`.detections.full_frame`).

        Returns
        -------
        DetectionSet
            Boxes in frame pixels (a box of a crop ends at the crop's edge), stamped ``stamp_ns``.
        """
        if not self.class_ids:
            return DetectionSet(stamp_ns, ())
        region = region or full_frame(bgr.shape[:2], self.settings.image_size)
        window = np.ascontiguousarray(bgr[region.y0 : region.y1, region.x0 : region.x1])
        boxes, classes, scores = self.backend.predict(window, region.input_hw)
        boxes = boxes + np.array([region.x0, region.y0, region.x0, region.y0], dtype=np.float32)
        found = [
            ((float(x0), float(y0), float(x1), float(y1)), self.names[int(cls)], float(score))
            for (x0, y0, x1, y1), cls, score in zip(boxes, classes, scores, strict=True)
        ]
        return DetectionSet(stamp_ns, with_depths(found, depth_m, self.depth))


class CropSchedule:
    """Which region each pass of a stream detects on, and the boxes a crop pass carries over.

    A full-frame pass when there is no fingertip, when the frame size
    changed, or when the last one is ``full_frame_period_s`` old (by capture
    stamps); else a crop around the fingertip (:func:`.detections.crop_around`).
    """

    def __init__(self, settings: OccluderSettings) -> None:
        self.settings = settings
        self._full: DetectionSet | None = None
        self._full_hw: tuple[int, int] | None = None

    def region(self, frame_hw: tuple[int, int], fingertip_px: tuple[float, float] | None, stamp_ns: int) -> Region:
        s = self.settings
        due = (
            self._full is None
            or self._full_hw != frame_hw
            or stamp_ns - self._full.stamp_ns >= s.full_frame_period_s * 1e9
        )
        if not s.crop_size_px or fingertip_px is None or due:
            return full_frame(frame_hw, s.image_size)
        return crop_around(frame_hw, fingertip_px, s.image_size, s.crop_size_px)

    def join(self, region: Region, found: DetectionSet, frame_hw: tuple[int, int]) -> DetectionSet:
        """The set to hand out after a pass on ``region`` that found ``found``."""
        if region.full:
            self._full, self._full_hw = found, frame_hw
            return found
        assert self._full is not None  # region() crops only after a full pass
        joined = join_crop(region, found.detections, self._full.detections, frame_hw, self.settings.iou)
        return DetectionSet(min(found.stamp_ns, self._full.stamp_ns), joined)


class OccluderStage(ABC):
    """Feeds frames to a detector and hands out the newest detections.

    With a :class:`CropSchedule` the passes alternate between the full frame
    and crops around the fingertip; without one every pass is full-frame.
    """

    def __init__(self, detector: OccluderDetector, schedule: CropSchedule | None = None) -> None:
        self.detector = detector
        self.schedule = schedule
        self.runs = 0
        self.full_runs = 0
        self.rate = RateMeter()
        self.durations_s: deque[tuple[bool, float]] = deque(maxlen=400)  # (full-frame pass, seconds)

    def _detect(self, frame: Frame, fingertip_px: tuple[float, float] | None) -> DetectionSet:
        assert frame.bgr is not None
        frame_hw = frame.bgr.shape[:2]
        region = self.schedule.region(frame_hw, fingertip_px, frame.stamp_ns) if self.schedule else None
        started = time.perf_counter()
        found = self.detector.detect(frame.bgr, frame.depth_m, frame.stamp_ns, region)
        full = region is None or region.full
        self.durations_s.append((full, time.perf_counter() - started))
        self.runs += 1
        self.full_runs += int(full)
        self.rate.tick()
        return self.schedule.join(region, found, frame_hw) if self.schedule and region else found

    @abstractmethod
    def submit(self, frame: Frame, fingertip_px: tuple[float, float] | None = None) -> None:
        """Offer a frame and its fingertip's raw pixel (the stage decides whether and when it is detected)."""

    @abstractmethod
    def latest(self) -> DetectionSet | None:
        """The newest detections, None before the first."""

    def close(self) -> None:  # noqa: B027 - optional: a stage without a thread has nothing to stop
        """Stop any thread."""


class InlineOccluders(OccluderStage):
    """Detects on every submitted frame, in the caller's thread."""

    def __init__(self, detector: OccluderDetector, schedule: CropSchedule | None = None) -> None:
        super().__init__(detector, schedule)
        self._latest: DetectionSet | None = None

    def submit(self, frame: Frame, fingertip_px: tuple[float, float] | None = None) -> None:
        self._latest = self._detect(frame, fingertip_px)

    def latest(self) -> DetectionSet | None:
        return self._latest


class BackgroundOccluders(OccluderStage):
    """Detects the newest submitted frame in its own thread at ``rate_hz`` (fewer when detection takes longer)."""

    def __init__(self, detector: OccluderDetector, rate_hz: float, schedule: CropSchedule | None = None) -> None:
        super().__init__(detector, schedule)
        self._period_s = 1.0 / rate_hz
        self._condition = threading.Condition()
        self._pending: tuple[Frame, tuple[float, float] | None] | None = None
        self._latest: DetectionSet | None = None
        self._closing = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="perception-occluders", daemon=True)
        self._thread.start()

    def submit(self, frame: Frame, fingertip_px: tuple[float, float] | None = None) -> None:
        with self._condition:
            self._pending = (frame, fingertip_px)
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
                (frame, fingertip_px), self._pending = self._pending, None
            # A fixed-rate schedule: a late detection is made up by the next one (at most one period behind).
            next_start = max(next_start + self._period_s, time.monotonic() - self._period_s)
            try:
                detections = self._detect(frame, fingertip_px)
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
