"""Frames from a webcam through OpenCV, grabbed in a thread (newest frame only), without depth.

OpenCV gives no capture time: a frame is stamped when ``read()`` returns it.
The intrinsics are ``perception.intrinsics`` (else the ZED 2 HD720 values)
fitted to the frame size. ``cv2.VideoCapture`` can be replaced (the tests
give the one of ``FakeWebcams`` in ``tests/fakes/opencv.py``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.services.perception.sources.base import (
    CameraReadError,
    Frame,
    LiveSource,
    SourceContext,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.opencv.config import OpenCVSourceConfig


class OpenCVSource(LiveSource):
    """See :class:`OpenCVSourceConfig`. ``video_capture`` opens the device (default ``cv2.VideoCapture``)."""

    def __init__(self, config: OpenCVSourceConfig, video_capture: Callable[[int | str], Any] | None = None) -> None:
        super().__init__()
        self.config = config
        self._video_capture = video_capture
        self._capture: Any = None
        #: The intrinsics of the last frame (None before the first).
        self.intrinsics: CameraIntrinsics | None = None

    def connect(self, context: SourceContext) -> None:
        import cv2

        self.context = context
        c = self.config
        capture = (self._video_capture or cv2.VideoCapture)(c.device)
        if not capture.isOpened():
            capture.release()
            raise SettingsError(f"setting perception.source.device = {c.device!r}: OpenCV cannot open the camera")
        if c.fourcc is not None:
            capture.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*c.fourcc))
        for prop, value in (
            (cv2.CAP_PROP_FRAME_WIDTH, c.width),
            (cv2.CAP_PROP_FRAME_HEIGHT, c.height),
            (cv2.CAP_PROP_FPS, c.fps),
        ):
            if value is not None:
                capture.set(prop, value)
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._capture = capture
        stamps = StrictlyIncreasingStamps()
        state: dict[str, Any] = {"last_ok": time.monotonic(), "index": 0}

        def grab() -> Frame | None:
            ok, bgr = capture.read()
            stamp = stamps()  # the frame has just arrived: the best capture time OpenCV offers
            if not ok:
                if time.monotonic() - state["last_ok"] > c.read_timeout_s:
                    raise CameraReadError(f"OpenCV camera {c.device!r} delivered no frame for {c.read_timeout_s} s")
                time.sleep(0.01)
                return None
            state["last_ok"] = time.monotonic()
            height, width = bgr.shape[:2]
            intrinsics = self.intrinsics = context.intrinsics_for(width, height, self.intrinsics)
            state["index"] += 1
            return Frame(stamp, bgr, None, intrinsics, state["index"] - 1, source_name=f"opencv:{c.device}")

        self.start_grabber(grab, "perception-opencv-grabber")

    def release(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
