"""Recordings that open as a scene: ``laif record export-foxglove`` and the recorder's live scene (laif.viz.export).

The exported file is read back with our reader (the raw channels unchanged, message for message) and with the
official TypeScript MCAP reader (tests/node: every foxglove channel decodes against @foxglove/schemas).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from laif.common.messages import Message
from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile
from laif.common.recording.writer import RecordingWriter
from laif.viz import topics
from laif.viz.export import VIZ_KIND, export_foxglove
from support.node_clients import check_mcap
from support.session import make_log, session_messages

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


def write_recording(path: Path, messages: list[tuple[str, Message, str]]) -> None:
    with RecordingWriter(path) as writer:
        for key, message, kind in messages:
            writer.write(key, message.encode(), message.stamp_ns + 1_000_000, message.stamp_ns, type(message), kind)


def raw(path: Path) -> list[tuple[str, int, int, bytes]]:
    with McapFile(path) as file:
        return [
            (m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in file.messages() if m.channel.kind != VIZ_KIND
        ]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("export")
    source, output = folder / "session.mcap", folder / "scene.mcap"
    write_recording(source, session())
    result = subprocess.run(
        [sys.executable, "-m", "laif", "record", "export-foxglove", str(source), "-o", str(output)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "scene messages" in result.stdout and "deploy/foxglove/laif.json" in result.stdout
    return source, output


def test_the_export_keeps_every_recorded_message_as_it_was_and_adds_the_scene(exported: tuple[Path, Path]) -> None:
    source, output = exported
    assert raw(output) == raw(source)  # topics, log and publish times, bytes: laif fuse reads the same file
    with McapFile(output) as file:
        channels = {c.topic: c for c in file.channels.values()}
        assert file.complete
    for topic in topics.VIZ_TOPICS:
        channel = channels[topic.topic]
        assert channel.kind == VIZ_KIND and channel.schema_name == topic.schema and channel.model is None
    assert channels["/camera/image"].message_encoding == "protobuf"
    assert channels["/metrics"].message_encoding == "json" and channels["/metrics"].schema_encoding == "jsonschema"


def test_scene_topics_are_selected_by_name_beside_key_expressions(exported: tuple[Path, Path]) -> None:
    with McapFile(exported[1]) as file:
        topics_read = {m.topic for m in file.messages(["/tf", f"laif/{CELL}/robot/*"])}
    assert topics_read == {"/tf", f"laif/{CELL}/robot/state"}


def test_every_scene_channel_decodes_with_the_official_typescript_reader(exported: tuple[Path, Path]) -> None:
    report = check_mcap(exported[1])
    for topic in topics.VIZ_TOPICS:
        entry = report["topics"][topic.topic]
        assert entry["messages"] > 0 and entry["decoded"] == entry["messages"] and entry["failed"] == 0, entry
    # The recorded laif channels validate against their own JSON schemas too (the preview's base64 included).
    assert report["topics"][f"laif/{CELL}/perception/cam0/preview"]["failed"] == 0


def test_a_file_with_a_scene_is_not_exported_again(exported: tuple[Path, Path], tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="already has the Foxglove scene"):
        export_foxglove(exported[1], tmp_path / "twice.mcap")


def test_the_export_does_not_overwrite_without_force(exported: tuple[Path, Path]) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "laif", "record", "export-foxglove", str(exported[0]), "-o", str(exported[1])],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 1 and "exists" in result.stderr and "--force" in result.stderr
