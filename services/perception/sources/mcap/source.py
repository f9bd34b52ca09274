"""Frames from a recording's ``CompressedImage`` channels (see :class:`McapSourceConfig`)."""

from __future__ import annotations

import base64
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from laif.common.errors import InvalidMessage, LaifError, SettingsError
from laif.common.messages import CameraIntrinsics, CompressedImage
from laif.common.recording import McapFile, RecordingError
from laif.services.perception.depth import depth_in_metres
from laif.services.perception.sources.base import Frame, FrameSource, SourceContext, StrictlyIncreasingStamps
from laif.services.perception.sources.mcap.config import McapSourceConfig


class McapSource(FrameSource):
    """See :class:`McapSourceConfig`."""

    def __init__(self, config: McapSourceConfig) -> None:
        super().__init__()
        self.config = config
        self.file: Any = None
        self.topic = ""
        self.depth_topic: str | None = None
        self.undecodable = 0
        self.loops = 0

    def connect(self, context: SourceContext) -> None:
        import cv2

        self.context = context
        self._cv2 = cv2
        try:
            self.file = McapFile(self.config.path)
            self.file.scan()
        except RecordingError as exc:
            raise SettingsError(f"setting perception.source.path = '{self.config.path}': {exc}") from None
        for problem in self.file.problems:
            context.logger.warning("mcap source: %s", problem)
        images = sorted(c.topic for c in self.file.channels.values() if c.model is CompressedImage)
        self.topic = self.config.topic or self._choose(images, context.camera)
        if self.topic not in images:
            raise SettingsError(
                f"setting perception.source.topic = {self.topic!r}: {self.config.path} has no CompressedImage "
                f"channel of that name (image channels: {images or 'none'})"
            )
        if self.topic.endswith("/preview"):
            context.logger.warning(
                "mcap source: replaying the annotated preview %s (downscaled, drawn on); record "
                "raw frames for faithful detections (laif record frames)",
                self.topic,
            )
        sibling = self.topic.rpartition("/")[0] + "/depth"
        self.depth_topic = self.config.depth_topic or (sibling if sibling in images else None)
        if self.depth_topic is not None and self.depth_topic not in images:
            raise SettingsError(
                f"setting perception.source.depth_topic = {self.depth_topic!r}: no such "
                f"CompressedImage channel in {self.config.path} (image channels: {images})"
            )
        context.logger.info(
            "mcap source: %s%s from %s",
            self.topic,
            f" with depth {self.depth_topic}" if self.depth_topic else "",
            self.config.path,
        )

    def _choose(self, images: list[str], camera: str) -> str:
        for suffix in (f"/{camera}/image", "/image", f"/{camera}/preview", "/preview"):
            found = [t for t in images if t.endswith(suffix)]
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                raise SettingsError(
                    f"setting perception.source.topic: {self.config.path} has several image channels {found}; name one"
                )
        raise SettingsError(
            f"setting perception.source.path = '{self.config.path}': the recording has no "
            "CompressedImage channel (record frames with `laif record frames`)"
        )

    def disconnect(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None

    def _decode(self, message: CompressedImage, depth: bool) -> NDArray[Any] | None:
        buffer = np.frombuffer(base64.b64decode(message.data), dtype=np.uint8)
        flag = self._cv2.IMREAD_UNCHANGED if depth else self._cv2.IMREAD_COLOR
        image = self._cv2.imdecode(buffer, flag)
        if image is None or (depth and image.ndim != 2):
            self.undecodable += 1
            self.context.logger.warning(
                "mcap source: cannot decode the %s frame at %d (%s)",
                "depth" if depth else "colour",
                message.stamp_ns,
                message.format,
            )
            return None
        return image

    def _messages(self, stop: threading.Event) -> Iterator[tuple[CompressedImage, CompressedImage | None]]:
        """(colour, depth or None) pairs in file order; a depth frame pairs with the colour frame of its stamp."""
        topics = [self.topic] + ([self.depth_topic] if self.depth_topic else [])
        held: CompressedImage | None = None
        for recorded in self.file.messages(topics):
            if stop.is_set():
                return
            try:
                message = CompressedImage.decode(recorded.data)
            except InvalidMessage as exc:
                self.undecodable += 1
                self.context.logger.warning("mcap source: skipping an invalid frame on %s: %s", recorded.topic, exc)
                continue
            if recorded.topic == self.topic:
                if held is not None:
                    yield held, None
                held = message
            elif held is not None and message.stamp_ns == held.stamp_ns:
                yield held, message
                held = None
        if held is not None:
            yield held, None

    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        if self.file is None:
            raise LaifError("mcap source: connect() first")
        stamps = StrictlyIncreasingStamps()
        intrinsics: CameraIntrinsics | None = None
        offset_ns = 0
        while not stop.is_set():
            first_stamp: int | None = None
            last_stamp = 0
            started = time.monotonic()
            index = 0
            for colour, depth in self._messages(stop):
                if first_stamp is None:
                    first_stamp = colour.stamp_ns
                last_stamp = colour.stamp_ns
                if self.config.realtime:
                    delay = started + (colour.stamp_ns - first_stamp) / 1e9 / self.config.speed - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        return
                bgr = self._decode(colour, depth=False)
                if bgr is None:
                    continue
                depth_m = None
                if depth is not None:
                    raw = self._decode(depth, depth=True)
                    if raw is not None and raw.shape[:2] == bgr.shape[:2]:
                        depth_m = depth_in_metres(raw, self.config.depth_scale_m)
                elif self.config.depth is not None:
                    depth_m = np.full(bgr.shape[:2], self.config.depth, dtype=np.float32)
                height, width = bgr.shape[:2]
                intrinsics = self.context.intrinsics_for(width, height, intrinsics)
                stamp = stamps() if self.config.restamp else stamps(colour.stamp_ns + offset_ns)
                self.frames_read += 1
                yield Frame(stamp, bgr, depth_m, intrinsics, index, source_name=f"{self.config.path}:{self.topic}")
                index += 1
            if not self.config.loop or first_stamp is None:
                return
            self.loops += 1
            offset_ns += last_stamp - first_stamp + 1

    def details(self) -> dict[str, Any]:
        return {
            **super().details(),
            "topic": self.topic,
            "depth_topic": self.depth_topic,
            "undecodable": self.undecodable,
            "loops": self.loops,
        }
