"""The recorder's live scene (laif.viz.export) against a real router: the same scene live as from its file."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from laif.common.messages import Message
from laif.common.recording.reader import McapFile
from laif.common.recording.writer import RecordingWriter
from laif.recording.recorder import McapRecorder
from laif.viz import topics
from laif.viz.export import VIZ_KIND, SceneChannels
from support.bus import subscribed
from support.session import make_log, session_messages
from support.waiting import wait_for

CELL = "test"


def session(preview: bool = True) -> list[tuple[str, Message, str]]:
    """Two synthetic repetitions (the second with the first's model), with a JPEG preview every 0.5 s."""
    if preview:
        pytest.importorskip("cv2")
    return session_messages(
        [make_log(1, np.eye(3) / 3, 1e4 * np.eye(3)), make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3)],
        CELL,
        preview=preview,
    )


def scene_messages(source: Path | bytes) -> list[tuple[str, bytes]]:
    with McapFile(source) as file:
        return [(m.topic, m.data) for m in file.messages() if m.channel.kind == VIZ_KIND]


def test_the_recorder_draws_the_same_scene_live_as_from_its_file(open_bus, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Recorded live with foxglove=True, then the file's own raw messages drawn again: the same bytes."""
    publisher = open_bus(CELL)
    path = tmp_path / "live.mcap"
    messages = [item for item in session(preview=False) if item[2] == "publish"]
    recorder = McapRecorder(publisher.session, path, cell=CELL, query_services=False, foxglove=True)
    with recorder:
        assert wait_for(lambda: subscribed(open_bus(CELL).session, f"laif/{CELL}/robot/state"), 10.0)
        for key, message, _kind in messages:
            publisher.session.put(key, message.encode())
        assert wait_for(lambda: recorder.stats.written >= len(messages), 30.0), recorder.stats.as_dict()
    live = scene_messages(path)
    assert {topic for topic, _ in live} == {t.topic for t in topics.VIZ_TOPICS} - {"/camera/image"}
    redrawn = io.BytesIO()
    with McapFile(path) as file, RecordingWriter(redrawn) as writer:
        scene = SceneChannels(writer)
        for recorded, message in file.decoded():
            if recorded.channel.kind == "publish":
                scene.add(recorded.topic, message, recorded.log_time_ns)
    assert scene_messages(redrawn.getvalue()) == live
    assert recorder.stats.scene_errors == 0
