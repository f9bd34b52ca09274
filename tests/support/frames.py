"""The recorded-frames tests' shared media: the hand video written as a recording of camera frames, and its
frames decoded by the video source."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from laif.recording.frames import write_frames
from support.shared import shared_path

MODELS = shared_path("LAIF_MODELS", "models")
VIDEO = shared_path("LAIF_MEDIA", "media") / "hand_landmarker_test_video.mp4"
FRAMES = 20
START_NS = 1_700_000_000_000_000_000


def models_missing() -> str | None:
    """Why the real models or the video are not there (None: they are)."""
    if (MODELS / "hand_landmarker.task").is_file() and (MODELS / "yolov8n_int8.tflite").is_file() and VIDEO.is_file():
        return None
    return f"models or media missing under {MODELS} / {VIDEO.parent}"


def write_video_frames(path: Path) -> Path:
    """The first :data:`FRAMES` frames of the video written to ``path`` as PNG camera frames of cell ``replay``."""
    written = write_frames(
        VIDEO, path, cell="replay", camera="cam0", image_format="png", max_frames=FRAMES, depth=0.6, start_ns=START_NS
    )
    assert written == FRAMES
    return path


def video_frames(count: int) -> list[np.ndarray]:
    from laif.services.perception.sources import SourceContext, VideoSourceConfig

    source = VideoSourceConfig(path=VIDEO, prefetch=0).create()
    source.connect(SourceContext())
    stop = threading.Event()
    frames = []
    try:
        for frame in source.frames(stop):
            frames.append(frame.bgr)
            if len(frames) == count:
                break
    finally:
        source.disconnect()
    return frames
