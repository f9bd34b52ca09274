"""What the fake camera SDKs (``zed.py``, ``realsense.py``) share: the test's side of one camera.

A fake records every call, serves frames of a scripted scene and can be
unplugged and plugged back; the SDK-specific part (its classes, enums,
timing and stamps) stays in each SDK's fake.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: ``scene(index, width, height) -> (bgr (H, W, 3) uint8, depth_m (H, W) float32, NaN for no depth)``.
Scene = Callable[[int, int, int], tuple[NDArray[np.uint8], NDArray[np.float32]]]


def moving_square(
    index: int, width: int, height: int, hole: bool = False
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """A grey gradient with a bright square that moves one pixel a frame; a plane at 0.8 m, the square at 0.5 m;
    ``hole``: no depth (NaN) in the top-left corner."""
    bgr = np.empty((height, width, 3), dtype=np.uint8)
    bgr[:] = (np.arange(width, dtype=np.uint32) * 255 // max(width - 1, 1)).astype(np.uint8)[None, :, None]
    depth = np.full((height, width), 0.8, dtype=np.float32)
    side = max(4, min(width, height) // 8)
    x0, y0 = (width // 4 + index) % max(width - side, 1), height // 2 - side // 2
    bgr[y0 : y0 + side, x0 : x0 + side] = (40, 200, 250)
    depth[y0 : y0 + side, x0 : x0 + side] = 0.5
    if hole:
        depth[: height // 10, : width // 10] = np.nan
    return bgr, depth


class ScriptedCamera:
    """One simulated camera as the test drives it: calls, the cable, the scene's frames (thread-safe where the
    SDK's threads meet the test's)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.served: list[int] = []
        self.lock = threading.Lock()
        self.plugged = True
        self.plugged_since_ns = 0
        self.generation = 0  # incremented at every replug: a new connection
        self._cache: tuple[int, int, int, tuple[NDArray[np.uint8], NDArray[np.float32]]] | None = None

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))

    def count(self, name: str) -> int:
        return sum(1 for call in list(self.calls) if call[0] == name)

    def names(self) -> list[str]:
        return [call[0] for call in list(self.calls)]

    def unplug(self) -> None:
        """The cable is pulled."""
        with self.lock:
            self.plugged = False

    def replug(self) -> None:
        """The cable is back: a new connection."""
        with self.lock:
            self.plugged = True
            self.plugged_since_ns = time.time_ns()
            self.generation += 1

    def scene_frame(self, index: int, width: int, height: int) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """The scene's frame ``index`` (computed once for the image and the depth)."""
        cache = self._cache
        if cache is not None and cache[:3] == (index, width, height):
            return cache[3]
        bgr, depth = self.scene(index, width, height)
        assert bgr.shape == (height, width, 3) and depth.shape == (height, width), "scene of the wrong size"
        self._cache = (index, width, height, (bgr, depth))
        return bgr, depth
