"""Recorded camera frames (the ``mcap`` source): written as Foxglove images and read back losslessly; a recording
without frames is named."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from laif.common import keys
from laif.common.errors import SettingsError
from laif.common.messages import CompressedImage
from laif.common.recording import McapFile, RecordingWriter
from laif.recording.frames import frame_topic
from support.frames import FRAMES, MODELS, START_NS, models_missing, video_frames, write_video_frames

cv2 = pytest.importorskip("cv2")
pytest.importorskip("mediapipe")
pytest.importorskip("ultralytics")
pytest.importorskip("ai_edge_litert")

if (missing := models_missing()) is not None:
    pytest.skip(missing, allow_module_level=True)

from laif.services.perception.settings import PerceptionSettings  # noqa: E402
from laif.services.perception.sources import SourceContext  # noqa: E402


@pytest.fixture(autouse=True)
def models_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_MODELS", str(MODELS))


@pytest.fixture(scope="module")
def frames_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_video_frames(tmp_path_factory.mktemp("frames") / "frames.mcap")


def test_frames_are_written_as_foxglove_images_and_read_back_losslessly(frames_mcap: Path) -> None:
    file = McapFile(frames_mcap)
    info = file.info()
    assert info["complete"]
    topics = {c["topic"]: c for c in info["channels"]}
    image, depth = topics[frame_topic("replay", "cam0")], topics[frame_topic("replay", "cam0", "depth")]
    assert image["messages"] == depth["messages"] == FRAMES and image["schema"] == "foxglove.CompressedImage"
    source = PerceptionSettings(source={"type": "mcap", "path": str(frames_mcap)}).source.create()
    source.connect(SourceContext(camera="cam0"))
    stop = threading.Event()
    try:
        frames = list(source.frames(stop))
    finally:
        source.disconnect()
    originals = video_frames(FRAMES)
    assert len(frames) == FRAMES
    for frame, original in zip(frames, originals, strict=True):
        np.testing.assert_array_equal(frame.bgr, original)  # PNG: the very pixels of the video
        assert frame.depth_m is not None and np.allclose(frame.depth_m, 0.6)
    # recorded capture stamps: frame i at START + i / fps
    assert frames[0].stamp_ns == START_NS and all(
        b.stamp_ns > a.stamp_ns for a, b in zip(frames, frames[1:], strict=False)
    )
    assert frames[0].intrinsics.width_px == 640 and frames[0].intrinsics.height_px == 360


def test_a_recording_without_frames_names_the_problem(tmp_path: Path) -> None:
    path = tmp_path / "no_frames.mcap"
    with RecordingWriter(path) as writer:
        writer.write_message(
            keys.PREVIEW.key("x", camera="cam0"),
            CompressedImage.from_bytes(START_NS, cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()),
            START_NS,
        )
    preview = PerceptionSettings(source={"type": "mcap", "path": str(path)}).source.create()
    preview.connect(SourceContext(camera="cam0"))  # only the annotated preview: replayed, with a warning
    assert preview.topic.endswith("/preview")  # type: ignore[attr-defined]
    preview.disconnect()
    missing = PerceptionSettings(source={"type": "mcap", "path": str(path), "topic": "laif/x/perception/cam0/image"})
    with pytest.raises(SettingsError, match="perception.source.topic"):
        missing.source.create().connect(SourceContext(camera="cam0"))
    with pytest.raises(SettingsError, match="perception.source.path"):
        PerceptionSettings(source={"type": "mcap", "path": str(tmp_path / "none.mcap")}).source.create().connect(
            SourceContext()
        )
