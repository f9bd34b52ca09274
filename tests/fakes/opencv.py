"""A fake of ``cv2.VideoCapture`` for tests without a webcam (like the ur_rtde fake).

:class:`FakeWebcams` holds the webcams that exist (device index or URL ->
frame size) and a scripted scene; its :meth:`FakeWebcams.VideoCapture` opens
one like ``cv2.VideoCapture`` (``isOpened()`` is False for a device that is
not there), records every call, paces ``read()`` at the frame rate, honours
``CAP_PROP_FRAME_WIDTH`` / ``HEIGHT`` requests for the sizes the webcam has,
and returns ``(False, None)`` while the webcam is unplugged
(:meth:`FakeWebcams.unplug` / :meth:`FakeWebcams.replug`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: ``scene(index, width, height) -> bgr (H, W, 3) uint8``.
Scene = Callable[[int, int, int], NDArray[np.uint8]]

# cv2's property numbers (fixed by OpenCV's API), so the fake needs no cv2.
CAP_PROP_FRAME_WIDTH, CAP_PROP_FRAME_HEIGHT, CAP_PROP_FPS, CAP_PROP_FOURCC, CAP_PROP_BUFFERSIZE = 3, 4, 5, 6, 38


def default_scene(index: int, width: int, height: int) -> NDArray[np.uint8]:
    """A grey gradient with a bright square that moves one pixel a frame."""
    bgr = np.empty((height, width, 3), dtype=np.uint8)
    bgr[:] = (np.arange(width, dtype=np.uint32) * 255 // max(width - 1, 1)).astype(np.uint8)[None, :, None]
    side = max(4, min(width, height) // 8)
    x0, y0 = (width // 4 + index) % max(width - side, 1), height // 2 - side // 2
    bgr[y0 : y0 + side, x0 : x0 + side] = (40, 200, 250)
    return bgr


class FakeCapture:
    def __init__(self, webcams: FakeWebcams, device: int | str) -> None:
        self._webcams, self.device = webcams, device
        self._sizes = webcams.devices.get(device)
        self._size = self._sizes[0] if self._sizes else (0, 0)
        self._requested: dict[int, float] = {}
        self._fps = webcams.fps
        self._next_ns = time.time_ns()
        self._index = 0
        self._released = False

    def isOpened(self) -> bool:  # cv2's names
        self._webcams.record("isOpened", self.device)
        return self._sizes is not None and not self._released

    def set(self, prop: int, value: float) -> bool:
        self._webcams.record("set", self.device, prop, value)
        self._requested[prop] = value
        if prop == CAP_PROP_FPS:
            self._fps = float(value)
        if prop in (CAP_PROP_FRAME_WIDTH, CAP_PROP_FRAME_HEIGHT) and self._sizes:
            width = int(self._requested.get(CAP_PROP_FRAME_WIDTH, self._size[0]))
            height = int(self._requested.get(CAP_PROP_FRAME_HEIGHT, self._size[1]))
            self._size = min(self._sizes, key=lambda s: abs(s[0] - width) + abs(s[1] - height))
        return True

    def get(self, prop: int) -> float:
        return {CAP_PROP_FRAME_WIDTH: self._size[0], CAP_PROP_FRAME_HEIGHT: self._size[1], CAP_PROP_FPS: self._fps}.get(
            prop, self._requested.get(prop, 0.0)
        )

    def read(self) -> tuple[bool, NDArray[np.uint8] | None]:
        webcams = self._webcams
        webcams.record("read", self.device)
        if self._released or self._sizes is None:
            return False, None
        if not webcams.plugged:
            time.sleep(0.01)
            return False, None
        delay = self._next_ns - time.time_ns()
        if delay > 0:
            time.sleep(delay * 1e-9)
        self._next_ns = max(self._next_ns, time.time_ns()) + int(1e9 / self._fps)
        frame = webcams.scene(self._index, *self._size)
        self._index += 1
        webcams.served += 1
        return True, frame

    def release(self) -> None:
        self._webcams.record("release", self.device)
        self._released = True


class FakeWebcams:
    """The webcams a machine has: ``devices`` maps a device (index or URL) to the frame sizes it offers (the
    first is its default)."""

    def __init__(
        self,
        devices: dict[int | str, list[tuple[int, int]]] | None = None,
        fps: float = 30.0,
        scene: Scene = default_scene,
    ) -> None:
        self.devices = {0: [(640, 480), (1280, 720)]} if devices is None else devices
        self.fps = fps
        self.scene = scene
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.plugged = True
        self.served = 0

    def VideoCapture(self, device: int | str, *args: Any) -> FakeCapture:
        self.record("VideoCapture", device)
        return FakeCapture(self, device)

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))

    def count(self, name: str) -> int:
        return sum(1 for call in list(self.calls) if call[0] == name)

    def unplug(self) -> None:
        self.plugged = False

    def replug(self) -> None:
        self.plugged = True
