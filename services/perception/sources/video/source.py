"""Frames from a video file, one image or an image folder, with constant or aligned depth."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from laif.common.errors import SettingsError
from laif.services.perception.depth import depth_in_metres
from laif.services.perception.sources.base import Frame, FrameSource, SourceContext, StrictlyIncreasingStamps
from laif.services.perception.sources.video.config import VideoSourceConfig

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
DEPTH_SUFFIXES = {".png", ".tif", ".tiff"}
_END = object()


def image_files(folder: Path, suffixes: set[str]) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


class VideoSource(FrameSource):
    """See :class:`VideoSourceConfig`."""

    def __init__(self, config: VideoSourceConfig) -> None:
        super().__init__()
        self.config = config
        self._capture: Any = None
        self._images: list[Path] | None = None
        self._depth_files: list[Path] | None = None
        self._constant_depth: float | None = None
        self._constant_image: NDArray[np.float32] | None = None
        self.fps = 30.0

    def connect(self, context: SourceContext) -> None:
        import cv2

        self.context = context
        self._cv2 = cv2
        path = Path(self.config.path)
        if path.is_dir():
            self._images = image_files(path, IMAGE_SUFFIXES)
            if not self._images:
                raise SettingsError(f"setting perception.source.path = '{path}': no images in the folder")
        elif path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            self._images = [path]
        elif path.is_file():
            self._capture = cv2.VideoCapture(str(path))
            if not self._capture.isOpened():
                raise SettingsError(f"setting perception.source.path = '{path}': OpenCV cannot open the video")
            self.fps = self._capture.get(cv2.CAP_PROP_FPS) or 30.0
        else:
            raise SettingsError(f"setting perception.source.path = '{path}': no such file or folder")
        if self.config.fps is not None:
            self.fps = self.config.fps
        depth = self.config.depth
        if isinstance(depth, float | int):
            if not depth > 0:
                raise SettingsError(f"setting perception.source.depth = {depth!r}: a constant depth must be > 0 m")
            self._constant_depth = float(depth)
        elif depth is not None:
            depth = Path(depth)
            if depth.is_dir():
                self._depth_files = image_files(depth, DEPTH_SUFFIXES)
            elif depth.is_file():
                self._depth_files = [depth]
            else:
                raise SettingsError(f"setting perception.source.depth = '{depth}': no such file or folder")
            if self._images is not None and len(self._depth_files) != len(self._images):
                raise SettingsError(
                    f"setting perception.source.depth = '{depth}': {len(self._depth_files)} depth "
                    f"images for {len(self._images)} colour images"
                )

    def disconnect(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None

    def _read_depth(self, index: int, shape: tuple[int, int]) -> NDArray[np.float32] | None:
        if self._constant_depth is not None:
            if self._constant_image is None or self._constant_image.shape != shape:
                self._constant_image = np.full(shape, self._constant_depth, dtype=np.float32)
                self._constant_image.setflags(write=False)
            return self._constant_image
        if self._depth_files is None:
            return None
        if index >= len(self._depth_files):
            raise SettingsError(
                f"setting perception.source.depth: no depth image for frame {index} "
                f"({len(self._depth_files)} depth images)"
            )
        raw = self._cv2.imread(str(self._depth_files[index]), self._cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2:
            raise SettingsError(
                f"setting perception.source.depth: '{self._depth_files[index]}' is not a single-channel depth image"
            )
        if raw.shape != shape:
            raise SettingsError(
                f"setting perception.source.depth: '{self._depth_files[index]}' is "
                f"{raw.shape[1]}x{raw.shape[0]}, the colour frame {shape[1]}x{shape[0]}"
            )
        return depth_in_metres(raw, self.config.depth_scale_m)

    def _decode(self, index: int) -> tuple[str, NDArray[np.uint8], NDArray[np.float32] | None] | None:
        """Frame ``index`` (name, colour, depth), or None at the end."""
        if self._images is not None:
            if index >= len(self._images):
                return None
            bgr = self._cv2.imread(str(self._images[index]), self._cv2.IMREAD_COLOR)
            if bgr is None:
                raise SettingsError(f"setting perception.source.path: cannot read image '{self._images[index]}'")
        else:
            ok, bgr = self._capture.read()
            if not ok:
                return None
        name = str(self._images[index]) if self._images is not None else str(self.config.path)
        return name, bgr, self._read_depth(index, bgr.shape[:2])

    def _rewind(self) -> None:
        if self._capture is not None:
            self._capture.set(self._cv2.CAP_PROP_POS_FRAMES, 0)

    def _decoded(self, stop: threading.Event) -> Iterator[tuple[str, NDArray[np.uint8], NDArray[np.float32] | None]]:
        """Decoded frames in order, looping if asked; ahead of the consumer in a thread when prefetching."""
        halt = threading.Event()  # set when the consumer leaves, so the reader stops too

        def in_order() -> Iterator[tuple[str, NDArray[np.uint8], NDArray[np.float32] | None]]:
            while True:
                index = 0
                while not (stop.is_set() or halt.is_set()) and (decoded := self._decode(index)) is not None:
                    yield decoded
                    index += 1
                if not self.config.loop or index == 0 or stop.is_set() or halt.is_set():
                    return
                self._rewind()

        if self.config.prefetch == 0:
            yield from in_order()
            return
        ahead: queue.Queue[Any] = queue.Queue(maxsize=self.config.prefetch)

        def hand_over(item: Any) -> None:
            while not halt.is_set():
                try:
                    ahead.put(item, timeout=0.1)
                    return
                except queue.Full:
                    continue

        def reader() -> None:
            try:
                for item in in_order():
                    hand_over(item)
            except BaseException as exc:  # noqa: BLE001 - raised again in the consumer
                hand_over(exc)
            hand_over(_END)

        thread = threading.Thread(target=reader, name="perception-video-reader", daemon=True)
        thread.start()
        try:
            while not stop.is_set():
                try:
                    item = ahead.get(timeout=0.1)
                except queue.Empty:
                    continue
                if item is _END:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            halt.set()
            thread.join(timeout=2.0)

    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        stamps = StrictlyIncreasingStamps()
        intrinsics = None
        started = time.monotonic()
        for index, (name, bgr, depth) in enumerate(self._decoded(stop)):
            if self.config.realtime:
                delay = started + index / self.fps - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    return
            height, width = bgr.shape[:2]
            intrinsics = self.context.intrinsics_for(width, height, intrinsics)
            self.frames_read += 1
            yield Frame(stamps(), bgr, depth, intrinsics, index, source_name=name)

    def details(self) -> dict[str, Any]:
        return {**super().details(), "fps": self.fps}
