"""Index fingertip (MediaPipe landmark 8) from the MediaPipe Tasks HandLandmarker, and the choice of hand."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from laif.common.errors import ModelFileError
from laif.services.perception.models import default_model_path, read_model_file, require_perception_extra

INDEX_FINGER_TIP = 8
MODEL_SETTING = "perception.hand.model_path"

Handedness = Literal["left", "right"]


class HandSettings(BaseModel):
    """The hand landmarker and how one hand is chosen when several are seen.

    ``select``: ``"score"`` the most confident hand (by default only one hand
    is tracked, the fastest; set ``num_hands`` to 2 to pick among two);
    ``"closest"`` the hand whose fingertip is nearest the last reported one
    (the most confident when there is none within ``closest_memory_s``);
    ``"handedness"`` only a hand labelled ``handedness`` (none: no hand);
    these two track two hands by default. MediaPipe labels handedness as
    if the image were mirrored (a selfie camera); ``swap_handedness`` swaps
    the labels for a camera that does not mirror, so they name the person's hand.
    """

    model_config = ConfigDict(extra="forbid")

    model_path: Path | None = Field(
        default_factory=lambda: default_model_path("hand_landmarker.task"),
        description="MediaPipe hand_landmarker.task (default $LAIF_MODELS/...).",
    )
    running_mode: Literal["video", "image"] = Field(
        default="video", description="video tracks across frames (faster); image treats every frame alone."
    )
    num_hands: int | None = Field(
        default=None,
        ge=1,
        le=8,
        description=(
            "Hands the landmarker tracks; None: 1 for select = 'score', else 2. While fewer are in view the palm "
            "detector runs on every frame, so 2 costs about twice the time of 1."
        ),
    )
    min_detection_confidence: float = Field(default=0.5, ge=0.0, le=1.0)
    min_presence_confidence: float = Field(default=0.5, ge=0.0, le=1.0)
    min_tracking_confidence: float = Field(default=0.5, ge=0.0, le=1.0)
    select: Literal["score", "closest", "handedness"] = "score"
    handedness: Handedness = "right"
    swap_handedness: bool = False
    closest_memory_s: float = Field(default=1.0, gt=0.0)

    @property
    def tracked_hands(self) -> int:
        """``num_hands``, or its default: choosing among hands needs at least two tracked."""
        return self.num_hands or (1 if self.select == "score" else 2)


@dataclass(frozen=True)
class HandCandidate:
    """One detected hand: its index fingertip in the raw (distorted) image and its label."""

    pixel_px: tuple[float, float]
    normalised: tuple[float, float]
    handedness: Handedness | None
    score: float
    landmarks_px: NDArray[np.float64]  # (21, 2) raw image pixels, for drawing


class HandSelector:
    """Chooses the hand to report among those of a frame (``HandSettings.select``), remembering the last one."""

    def __init__(self, settings: HandSettings) -> None:
        self.settings = settings
        self._last: tuple[int, tuple[float, float]] | None = None

    def choose(self, candidates: list[HandCandidate], stamp_ns: int) -> HandCandidate | None:
        mode = self.settings.select
        if mode == "handedness":
            candidates = [c for c in candidates if c.handedness == self.settings.handedness]
        if not candidates:
            return None
        chosen = max(candidates, key=lambda c: c.score)
        if mode == "closest" and self._last is not None:
            last_stamp, (lu, lv) = self._last
            if stamp_ns - last_stamp <= self.settings.closest_memory_s * 1e9:
                chosen = min(candidates, key=lambda c: math.hypot(c.pixel_px[0] - lu, c.pixel_px[1] - lv))
        self._last = (stamp_ns, chosen.pixel_px)
        return chosen


class HandDetector:
    """MediaPipe Tasks ``HandLandmarker`` on BGR frames (VIDEO mode: strictly increasing timestamps)."""

    def __init__(self, settings: HandSettings, running_mode: Literal["video", "image"] | None = None) -> None:
        self.settings = settings
        self.running_mode = running_mode or settings.running_mode
        require_perception_extra("the hand detector (MediaPipe)", "mediapipe")
        model = read_model_file(settings.model_path, MODEL_SETTING, "MediaPipe hand landmarker model")
        import cv2
        import mediapipe as mp
        from mediapipe.tasks.python import BaseOptions, vision

        self._cv2, self._mp = cv2, mp
        options = vision.HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_buffer=model),
            running_mode=vision.RunningMode.VIDEO if self.running_mode == "video" else vision.RunningMode.IMAGE,
            num_hands=settings.tracked_hands,
            min_hand_detection_confidence=settings.min_detection_confidence,
            min_hand_presence_confidence=settings.min_presence_confidence,
            min_tracking_confidence=settings.min_tracking_confidence,
        )
        try:
            self._landmarker: Any = vision.HandLandmarker.create_from_options(options)
        except Exception as exc:  # noqa: BLE001 - MediaPipe raises RuntimeError/ValueError for a file that is not a model
            raise ModelFileError(
                f"setting {MODEL_SETTING} = '{settings.model_path}': not a MediaPipe hand landmarker model: {exc}"
            ) from None
        self._last_ms = -1

    def detect(self, bgr: NDArray[np.uint8], stamp_ns: int) -> list[HandCandidate]:
        """Every hand in the frame (raw pixels of landmark 8, normalised coordinates, label, score)."""
        height, width = bgr.shape[:2]
        image = self._mp.Image(
            image_format=self._mp.ImageFormat.SRGB, data=self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        )
        if self.running_mode == "video":
            self._last_ms = max(stamp_ns // 1_000_000, self._last_ms + 1)
            result = self._landmarker.detect_for_video(image, self._last_ms)
        else:
            result = self._landmarker.detect(image)
        candidates = []
        for landmarks, categories in zip(result.hand_landmarks, result.handedness, strict=True):
            points = np.array([(lm.x * width, lm.y * height) for lm in landmarks], dtype=np.float64)
            tip = landmarks[INDEX_FINGER_TIP]
            best = categories[0] if categories else None
            label: Handedness | None = None
            if best is not None and best.category_name in ("Left", "Right"):
                label = "left" if best.category_name == "Left" else "right"
                if self.settings.swap_handedness:
                    label = "right" if label == "left" else "left"
            candidates.append(
                HandCandidate(
                    pixel_px=(float(points[INDEX_FINGER_TIP, 0]), float(points[INDEX_FINGER_TIP, 1])),
                    normalised=(float(tip.x), float(tip.y)),
                    handedness=label,
                    score=float(min(1.0, max(0.0, best.score))) if best is not None else 0.0,
                    landmarks_px=points,
                )
            )
        return candidates

    def close(self) -> None:
        landmarker, self._landmarker = self._landmarker, None
        if landmarker is not None:
            landmarker.close()
