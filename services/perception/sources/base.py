"""What every camera backend provides: connect/disconnect and an iterator of :class:`Frame`."""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from laif.common.bus import Bus
from laif.common.errors import LaifError, SettingsError
from laif.common.messages import CameraIntrinsics
from laif.common.occlusion import Box
from laif.common.reference import ZED2_HD720
from laif.services.perception.camera import fit_intrinsics


class CameraReadError(LaifError):
    """A camera that stopped delivering frames."""


@dataclass(frozen=True)
class SimulatedDetection:
    """What the simulated camera "detects" directly, in place of the image models.

    ``pixel_uv_px`` is None when the fingertip is out of view; ``depth_m`` is
    the depth read at the fingertip (NaN for a hole); ``boxes`` are the
    simulated detector's boxes with their centre depths; ``hidden`` is the
    ground truth (the occluder is really in the way), for evaluation only.
    """

    pixel_uv_px: tuple[float, float] | None
    depth_m: float
    boxes: tuple[Box, ...] = ()
    hidden: bool = False


@dataclass(frozen=True)
class Frame:
    """One camera frame.

    ``stamp_ns`` is the capture time (ns since the UNIX epoch); ``bgr`` the
    colour image (H, W, 3) uint8, or None for the simulated camera;
    ``depth_m`` the depth aligned to the colour image, float32 metres with
    NaN for holes, or None when the source has no depth; ``intrinsics`` the
    intrinsics and distortion of ``bgr``; ``simulated`` is set only by the
    ``sim`` source.
    """

    stamp_ns: int
    bgr: NDArray[np.uint8] | None
    depth_m: NDArray[np.float32] | None
    intrinsics: CameraIntrinsics
    index: int = 0
    simulated: SimulatedDetection | None = None
    source_name: str = ""


@dataclass
class SourceContext:
    """What a source may use: the bus (None without Zenoh), names, the configured intrinsics."""

    camera: str = "cam0"
    cell: str = "default"
    bus: Bus | None = None
    intrinsics: CameraIntrinsics | None = None
    scale_intrinsics: bool = True
    logger: logging.Logger = field(default_factory=lambda: logging.getLogger("laif.perception.source"))

    def intrinsics_for(self, width: int, height: int, current: CameraIntrinsics | None = None) -> CameraIntrinsics:
        """The configured (else ZED 2 HD720) intrinsics fitted to a ``width`` x ``height`` image.

        ``current`` is returned as it is when it already has that size, so a
        stream of same-sized frames fits once.
        """
        if current is not None and (current.width_px, current.height_px) == (width, height):
            return current
        try:
            return fit_intrinsics(self.intrinsics or ZED2_HD720, width, height, self.scale_intrinsics)
        except ValueError as exc:
            raise SettingsError(f"setting perception.intrinsics: {exc}") from None


class StrictlyIncreasingStamps:
    """Capture stamps from the wall clock, forced strictly increasing (a clock step never reorders frames)."""

    def __init__(self) -> None:
        self._last = 0

    def __call__(self, stamp_ns: int | None = None) -> int:
        stamp = time.time_ns() if stamp_ns is None else int(stamp_ns)
        self._last = max(stamp, self._last + 1)
        return self._last


class FrameSource(ABC):
    """A camera backend: ``connect``, iterate :meth:`frames`, ``disconnect`` (also as a context manager).

    :meth:`frames` yields until the source ends or ``stop`` is set; it must
    return promptly once ``stop`` is set (block on reads with timeouts).
    """

    #: True for sources whose frames carry a :class:`SimulatedDetection` (the image models are skipped).
    simulated: bool = False

    def __init__(self) -> None:
        self.context = SourceContext()
        self.frames_read = 0

    @abstractmethod
    def connect(self, context: SourceContext) -> None:
        """Open the device or file; raise a :class:`~laif.common.errors.LaifError` naming the setting on failure."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the device or file (idempotent)."""

    @abstractmethod
    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        """Frames in capture order until the source ends or ``stop`` is set."""

    def details(self) -> dict[str, Any]:
        """Figures for the service's status."""
        return {"frames_read": self.frames_read}

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.disconnect()


class SourceEnded(Exception):
    """Raised by a grab function when a recording reaches its end (a normal end, not an error)."""


class LatestFrameGrabber:
    """Reads a live camera in its own thread and keeps only the newest frame.

    A live camera keeps producing while a frame is processed; reading it in
    the processing loop would hand out frames that waited in the driver's
    buffer. ``grab()`` returns a new :class:`Frame` or None (timeout) and is
    called in the grabber thread; :meth:`frames` yields each newest frame once.
    """

    def __init__(self, grab: Any, name: str, timeout_s: float = 1.0) -> None:
        self._grab = grab
        self._timeout_s = timeout_s
        self._condition = threading.Condition()
        self._latest: Frame | None = None
        self._error: BaseException | None = None
        self._ended = False
        self._halt = threading.Event()
        self.dropped = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._halt.is_set():
                frame = self._grab()
                if frame is None:
                    continue
                with self._condition:
                    if self._latest is not None:
                        self.dropped += 1
                    self._latest = frame
                    self._condition.notify_all()
        except SourceEnded:
            pass
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer, which raises it
            with self._condition:
                self._error = exc
                self._condition.notify_all()
        finally:
            with self._condition:
                self._ended = True
                self._condition.notify_all()

    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        while not stop.is_set():
            with self._condition:
                self._condition.wait_for(lambda: self._latest is not None or self._ended, timeout=0.1)
                frame, self._latest = self._latest, None
                if frame is None and self._ended:
                    if self._error is not None:
                        raise self._error
                    return
            if frame is not None:
                yield frame

    def close(self) -> None:
        self._halt.set()
        self._thread.join(timeout=self._timeout_s + 1.0)


class LiveSource(FrameSource):
    """A live camera read by a :class:`LatestFrameGrabber`.

    Subclasses open the device in :meth:`connect`, then call
    :meth:`start_grabber` with their grab function, and close the device in
    :meth:`release`.
    """

    def __init__(self) -> None:
        super().__init__()
        self._grabber: LatestFrameGrabber | None = None

    def start_grabber(self, grab: Any, name: str, timeout_s: float = 1.0) -> None:
        self._grabber = LatestFrameGrabber(grab, name, timeout_s)

    def release(self) -> None:
        """Close the device (after the grabber thread has stopped)."""

    def disconnect(self) -> None:
        if self._grabber is not None:
            self._grabber.close()
            self._grabber = None
        self.release()

    def frames(self, stop: threading.Event) -> Iterator[Frame]:
        assert self._grabber is not None, "connect() first"
        for frame in self._grabber.frames(stop):
            self.frames_read += 1
            yield frame

    def details(self) -> dict[str, Any]:
        return {**super().details(), "dropped": self._grabber.dropped if self._grabber is not None else 0}
