"""The perception service: source frames -> :class:`FramePipeline` -> fingertip observations on Zenoh."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from typing import Any, ClassVar

import numpy as np

from laif.common import keys
from laif.common.service import Service
from laif.services.perception.pipeline import FramePipeline
from laif.services.perception.preview import Previewer
from laif.services.perception.settings import PerceptionSettings
from laif.services.perception.sources import FrameSource, SourceContext
from laif.services.perception.stats import RateMeter


class PerceptionService(Service[PerceptionSettings]):
    """Publishes one :class:`~laif.common.messages.FingertipObservation` per processed frame."""

    name: ClassVar[str] = keys.Service.PERCEPTION
    settings_model = PerceptionSettings
    # Ready once the first frame went through the models and out: the models load and the camera opens by then.
    ready_on_start: ClassVar[bool] = False

    source: FrameSource | None = None
    pipeline: FramePipeline | None = None

    def start(self) -> None:
        s = self.settings
        self.frame_rate = RateMeter()
        self.detections = 0
        self.published = 0
        self.latencies_ms: deque[float] = deque(maxlen=1000)
        self.source_finished = False
        source = s.source.create()
        # Models first: a missing model fails the start before any device is opened.
        self.pipeline = FramePipeline.create(
            s.camera, s.optical_frame, s.hand, s.occluders, s.depth, simulated=source.simulated, noise=s.noise
        )
        self.publisher = self.bus.publisher(keys.FINGERTIP.key(s.cell, camera=s.camera))
        self.previewer = None
        if s.preview.enabled:
            preview = self.bus.publisher(keys.PREVIEW.key(s.cell, camera=s.camera), drop_when_congested=True)
            self.previewer = Previewer(s.preview, preview, s.camera, s.optical_frame)
        self.source = source  # disconnected at shutdown even if connect() fails halfway
        source.connect(
            SourceContext(
                camera=s.camera,
                cell=s.cell,
                bus=self.bus,
                intrinsics=s.intrinsics,
                scale_intrinsics=s.scale_intrinsics,
                logger=self.logger,
            )
        )

    def run(self, stop: threading.Event) -> None:
        assert self.source is not None and self.pipeline is not None
        with contextlib.closing(self.source.frames(stop)) as frames:
            for frame in frames:
                result = self.pipeline.process(frame)
                self.publisher.put(result.observation)
                self.latencies_ms.append((time.time_ns() - frame.stamp_ns) * 1e-6)
                self.published += 1
                if self.published == 1:
                    self.mark_ready()
                self.detections += int(result.observation.hand_detected)
                self.frame_rate.tick()
                if self.previewer is not None:
                    self.previewer.offer(frame, result)
        if not stop.is_set():
            self.source_finished = True
            self.logger.info("source ended after %d frames; waiting for the stop signal", self.published)
            stop.wait()

    def shutdown(self) -> None:
        if self.source is not None:
            self.source.disconnect()
        if self.pipeline is not None:
            self.pipeline.close()

    def status_details(self) -> dict[str, Any]:
        if self.source is None or self.pipeline is None:
            return {}
        latencies = np.array(list(self.latencies_ms), dtype=float)  # list(): one atomic copy of the deque
        occluders = self.pipeline.occluders
        passes = list(occluders.durations_s) if occluders is not None else []  # list(): one atomic copy

        def detect_ms_p50(full: bool | None) -> float | None:
            seconds = [s for is_full, s in passes if full is None or is_full == full]
            return float(np.median(seconds)) * 1e3 if seconds else None

        return {
            "frames": self.published,
            "frame_hz": self.frame_rate.rate(),
            "detections": self.detections,
            "detection_rate": self.detections / self.published if self.published else 0.0,
            "occluder_runs": occluders.runs if occluders is not None else 0,
            "occluder_hz": occluders.rate.rate() if occluders is not None else 0.0,
            "occluder_full_runs": occluders.full_runs if occluders is not None else 0,
            "occluder_ms_p50": detect_ms_p50(None),
            "occluder_full_ms_p50": detect_ms_p50(True),
            "occluder_crop_ms_p50": detect_ms_p50(False),
            "stale_occluder_frames": self.pipeline.stale_boxes,
            "frame_to_publish_ms_p50": float(np.percentile(latencies, 50)) if latencies.size else None,
            "frame_to_publish_ms_p99": float(np.percentile(latencies, 99)) if latencies.size else None,
            "previews": self.previewer.sent if self.previewer is not None else 0,
            "source_finished": self.source_finished,
            "source": self.source.details(),
        }
