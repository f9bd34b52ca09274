"""Frames from a webcam through OpenCV, grabbed in a thread (newest frame only), without depth."""

from __future__ import annotations

import time
from typing import Any

from laif.common.errors import LaifError, SettingsError
from laif.services.perception.sources.base import (
    Frame,
    LiveSource,
    SourceContext,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.opencv.config import OpenCVSourceConfig


class CameraReadError(LaifError):
    """A camera that stopped delivering frames."""


class OpenCVSource(LiveSource):
    """See :class:`OpenCVSourceConfig`."""

    def __init__(self, config: OpenCVSourceConfig) -> None:
        super().__init__()
        self.config = config
        self._capture: Any = None

    def connect(self, context: SourceContext) -> None:
        import cv2

        self.context = context
        c = self.config
        capture = cv2.VideoCapture(c.device)
        if not capture.isOpened():
            raise SettingsError(f"setting perception.source.device = {c.device!r}: OpenCV cannot open the camera")
        if c.fourcc is not None:
            capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*c.fourcc))
        for prop, value in ((cv2.CAP_PROP_FRAME_WIDTH, c.width), (cv2.CAP_PROP_FRAME_HEIGHT, c.height),
                            (cv2.CAP_PROP_FPS, c.fps)):
            if value is not None:
                capture.set(prop, value)
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._capture = capture
        stamps = StrictlyIncreasingStamps()
        state: dict[str, Any] = {"intrinsics": None, "last_ok": time.monotonic(), "index": 0}

        def grab() -> Frame | None:
            ok, bgr = capture.read()
            stamp = stamps()  # the frame has just arrived: the best capture time OpenCV offers
            if not ok:
                if time.monotonic() - state["last_ok"] > c.read_timeout_s:
                    raise CameraReadError(f"camera {c.device!r} delivered no frame for {c.read_timeout_s} s")
                time.sleep(0.01)
                return None
            state["last_ok"] = time.monotonic()
            height, width = bgr.shape[:2]
            intrinsics = state["intrinsics"] = context.intrinsics_for(width, height, state["intrinsics"])
            state["index"] += 1
            return Frame(stamp, bgr, None, intrinsics, state["index"] - 1, source_name=f"opencv:{c.device}")

        self.start_grabber(grab, "perception-opencv-grabber")

    def release(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
