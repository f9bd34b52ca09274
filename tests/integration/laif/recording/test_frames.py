"""Recorded camera frames replayed through the perception pipeline (the ``mcap`` source) with the real models.

Needs the ``perception`` extra (mediapipe, ultralytics, ai-edge-litert,
OpenCV) and the shared models and media (``$LAIF_MODELS``, ``$LAIF_MEDIA``);
skipped without them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.messages import FingertipObservation
from laif.common.recording import McapFile
from laif.recording.frames import frame_topic
from support.frames import FRAMES, MODELS, START_NS, models_missing, video_frames, write_video_frames
from support.services import ServiceThread
from support.waiting import wait_for

pytest.importorskip("mediapipe")
pytest.importorskip("ultralytics")
pytest.importorskip("ai_edge_litert")

if (missing := models_missing()) is not None:
    pytest.skip(missing, allow_module_level=True)

from laif.services.perception.depth import DepthSettings
from laif.services.perception.hands import HandSettings
from laif.services.perception.occluders import OccluderSettings
from laif.services.perception.pipeline import FramePipeline
from laif.services.perception.service import PerceptionService
from laif.services.perception.settings import PerceptionSettings


@pytest.fixture(autouse=True)
def models_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_MODELS", str(MODELS))


@pytest.fixture(scope="module")
def frames_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video_frames(tmp_path_factory.mktemp("frames") / "frames.mcap")


def test_the_service_replays_recorded_frames_through_mediapipe_and_yolo(
    frames_mcap: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    settings = PerceptionSettings(
        cell="replay",
        zenoh=client_settings,
        camera="cam0",
        source={"type": "mcap", "path": str(frames_mcap)},
        occluders={"rate_hz": 30.0},
    )
    bus = open_bus("replay")
    observations: list[FingertipObservation] = []
    bus.subscribe(keys.FINGERTIP.key("replay", camera="cam0"), FingertipObservation, observations.append)
    service = ServiceThread(PerceptionService, settings)
    try:
        assert wait_for(lambda: len(observations) >= FRAMES or service.exit_code is not None, 90.0, poll_s=0.1)
    finally:
        code = service.stop(20.0)
    assert code == 0 and len(observations) == FRAMES
    recorded = [m.publish_time_ns for m in McapFile(frames_mcap).messages([frame_topic("replay", "cam0")])]
    assert [o.stamp_ns for o in observations] == recorded  # the recorded capture stamps go through
    detected = [o for o in observations if o.hand_detected]
    assert len(detected) >= 0.9 * FRAMES
    assert all(o.depth_m == pytest.approx(0.6) for o in detected)
    assert any(o.occluder_age_s is not None for o in observations)  # YOLO ran on the replayed frames
    # The same fingertips as the pipeline finds on the video's own frames.
    pipeline = FramePipeline.create(
        "cam0",
        "cam0_optical",
        HandSettings(model_path=MODELS / "hand_landmarker.task"),
        OccluderSettings(enabled=False),
        DepthSettings(),
    )
    try:
        from laif.services.perception.sources import Frame

        direct = [
            pipeline.process(Frame(START_NS + i * 33_000_000, bgr, None, observations[0].intrinsics, i))
            for i, bgr in enumerate(video_frames(FRAMES))
        ]
    finally:
        pipeline.close()
    for replayed, reference in zip(observations, direct, strict=True):
        assert replayed.hand_detected == reference.observation.hand_detected
        if replayed.hand_detected:
            assert np.hypot(*np.subtract(replayed.pixel_uv_px, reference.observation.pixel_uv_px)) < 1.0
