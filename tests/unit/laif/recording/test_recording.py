"""Recording to MCAP, reading back (and recovering), replaying, and re-fusing offline (laif.recording)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from laif.cli import main as laif_main
from laif.common import keys
from laif.common.messages import CompressedImage, RobotState
from laif.common.recording import DamagedRecordingError, McapFile, NotMcapError, RecordingError, RecordingWriter
from laif.common.recording.copy import copy_recording
from laif.common.samples import sample_messages
from support.recording import CELL, topic_key, write_samples
from support.robot import circling_state


def many_states(output: io.BytesIO | Path, count: int, chunk_size: int = 8192) -> list[RobotState]:
    states = [circling_state(1_700_000_000_000_000_000 + k * 2_000_000, k * 0.002) for k in range(count)]
    with RecordingWriter(output, chunk_size=chunk_size) as writer:
        for state in states:
            writer.write_message(keys.ROBOT_STATE.key(CELL), state, state.stamp_ns + 500_000)
    return states


# -- format ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("target", ["bytesio", "file"])
def test_messages_round_trip_with_one_channel_per_key_and_their_schemas(tmp_path: Path, target: str) -> None:
    output: io.BytesIO | Path = io.BytesIO() if target == "bytesio" else tmp_path / "rec.mcap"
    written = write_samples(output)
    data = output.getvalue() if isinstance(output, io.BytesIO) else output.read_bytes()
    source = data if target == "bytesio" else output
    with McapFile(source) as file:
        read = list(file.messages())
        assert file.complete and not file.problems
        assert [(m.topic, m.data) for m in read] == [(k, m.encode()) for k, m in written]
        for message, (_key, original) in zip(read, written, strict=True):
            assert message.publish_time_ns == original.stamp_ns  # publish time = capture stamp
            assert message.decode() == original
        topics = {m.topic for m in read}
        assert len(file.channels) == len(topics)  # one channel per key
        for channel in file.channels.values():
            assert channel.message_encoding == "json" and channel.schema_encoding == "jsonschema"
            assert json.loads(channel.schema_data) == channel.model.model_json_schema()  # type: ignore[union-attr]
        image = next(c for c in file.channels.values() if c.model is CompressedImage)
        assert image.schema_name == "foxglove.CompressedImage"  # Foxglove's image panel shows it
        assert next(c for c in file.channels.values() if c.topic.endswith("/status/fusion")).kind == "reply"
    # The official reader agrees (what Foxglove and the mcap CLI see).
    reader = make_reader(io.BytesIO(data))
    official = [
        (channel.topic, schema.encoding, message.data)
        for schema, channel, message in reader.iter_messages(log_time_order=False)
    ]
    assert official == [(k, "jsonschema", m.encode()) for k, m in written]
    assert reader.get_summary().statistics.message_count == len(written)
    assert any(c.compression == "zstd" for c in reader.get_summary().chunk_indexes)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_the_fast_message_path_writes_the_bytes_mcap_writes(compression: str) -> None:
    """RecordingWriter appends message records itself (speed); the file is mcap's own, byte for byte."""
    files = []
    samples = [(key, m) for m in sample_messages(covariance_ticks=5).values() if (key := topic_key(m)) is not None]
    for fast in (False, True):
        buffer = io.BytesIO()
        with RecordingWriter(buffer, compression=compression, chunk_size=4096, fast_path=fast) as writer:  # type: ignore[arg-type]
            assert writer.fast_path is fast
            writer.add_metadata("laif.recording", {"cell": CELL})
            for copy in range(40):
                for key, message in samples:  # out-of-order log times too: the chunk and file bounds must agree
                    writer.write_message(key, message, log_time_ns=message.stamp_ns + 7919 * (copy % 7))
                writer.write(f"laif/{CELL}/experimental/thing", b'{"n": %d}' % copy, 10**18 - copy, copy)
                if copy == 20:
                    writer.flush()
        files.append(buffer.getvalue())
    assert files[0] == files[1]
    summary = make_reader(io.BytesIO(files[1])).get_summary()
    assert summary.statistics.message_count == sum(1 for _ in McapFile(files[1]).messages()) > 40 * 5


def test_every_channel_schema_validates_its_messages() -> None:
    buffer = io.BytesIO()
    write_samples(buffer, copies=1)
    file = McapFile(buffer.getvalue())
    validators = {}
    for message in file.messages():
        channel = message.channel
        if channel.id not in validators:
            schema = json.loads(channel.schema_data)
            jsonschema.validators.validator_for(schema).check_schema(schema)
            validators[channel.id] = jsonschema.validators.validator_for(schema)(schema)
        validators[channel.id].validate(json.loads(message.data))
    assert len(validators) == len({type(m) for m in sample_messages(covariance_ticks=5).values() if topic_key(m)})
    # and a payload the model refuses is refused by the schema too
    state = json.loads(circling_state(1, 0.0).encode())
    state["mode"] = "dancing"
    schema = json.loads(next(c for c in file.channels.values() if c.model is RobotState).schema_data)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(state, schema)


# -- damage ---------------------------------------------------------------------------------------


def test_a_truncated_file_gives_a_clear_error_and_recovers_every_complete_chunk() -> None:
    buffer = io.BytesIO()
    states = many_states(buffer, 2000)
    data = buffer.getvalue()
    complete = McapFile(data)
    chunks = make_reader(io.BytesIO(data)).get_summary().chunk_indexes
    assert complete.complete and len(chunks) > 10
    for cut in (
        chunks[5].chunk_start_offset + 100,
        chunks[-1].chunk_start_offset + chunks[-1].chunk_length + 5,
        len(data) - 3,
    ):
        with pytest.raises(DamagedRecordingError, match="truncated|no footer"):
            list(McapFile(data[:cut], strict=True).messages())
        file = McapFile(data[:cut])
        recovered = [m.decode() for m in file.messages()]
        whole = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        expected = sum(1 for s in states if s.stamp_ns + 500_000 <= whole[-1].message_end_time)
        assert recovered == states[: len(recovered)] and len(recovered) >= expected  # a prefix, every whole chunk
        assert any("truncated" in p or "no footer" in p for p in file.problems), file.problems
        assert not file.complete


@pytest.mark.parametrize("which", [0, 4])
def test_a_corrupt_chunk_is_skipped_and_the_others_are_read(which: int) -> None:
    buffer = io.BytesIO()
    states = many_states(buffer, 1000)
    data = bytearray(buffer.getvalue())
    chunk = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes[which]
    lost = [s for s in states if chunk.message_start_time <= s.stamp_ns + 500_000 <= chunk.message_end_time]
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 8] = bytes(b ^ 0x5A for b in data[middle : middle + 8])
    with pytest.raises(DamagedRecordingError, match=f"chunk at byte {chunk.chunk_start_offset}.*corrupt"):
        list(McapFile(bytes(data), strict=True).messages())
    file = McapFile(bytes(data))
    recovered = [m.decode() for m in file.messages()]
    # Chunk 0 held the channel record: the laif.channel metadata still names the later chunks' messages.
    assert recovered == [s for s in states if s not in lost]
    assert len(file.problems) == 1 and "corrupt" in file.problems[0]


def test_broken_record_framing_is_skipped_to_the_next_valid_chunk() -> None:
    buffer = io.BytesIO()
    states = many_states(buffer, 600)
    data = bytearray(buffer.getvalue())
    chunks = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes
    data[chunks[2].chunk_start_offset : chunks[2].chunk_start_offset + 9] = b"\xee" * 9  # opcode and length gone
    file = McapFile(bytes(data))
    recovered = [m.decode() for m in file.messages()]
    assert len(recovered) < len(states) and recovered[0] == states[0] and recovered[-1] == states[-1]
    assert any("unreadable bytes" in p for p in file.problems)


def test_files_that_are_not_mcap_are_refused_clearly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text('{"not": "an mcap file"}')
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="not an MCAP file"):
        McapFile(text)
    with pytest.raises(NotMcapError, match="empty"):
        McapFile(empty)
    with pytest.raises(NotMcapError):
        McapFile(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(RecordingError, match="no such recording"):
        McapFile(tmp_path / "missing.mcap")
    assert issubclass(NotMcapError, RecordingError)
    assert laif_main(["record", "info", str(text)]) == 1
    assert "not an MCAP file" in capsys.readouterr().err


def test_info_and_repair(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "states.mcap"
    many_states(path, 1500)
    assert laif_main(["record", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    [channel] = info["channels"]
    assert info["complete"] and channel["topic"] == keys.ROBOT_STATE.key(CELL) and channel["messages"] == 1500
    assert channel["rate_hz"] == pytest.approx(500.0) and info["duration_s"] == pytest.approx(2.998)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert laif_main(["record", "info", str(broken)]) == 1  # damaged: still summarised
    assert "truncated" in capsys.readouterr().out
    fixed = tmp_path / "fixed.mcap"
    result = copy_recording(broken, fixed)
    assert 0 < result["messages"] < 1500 and result["problems"]
    reader = make_reader(open(fixed, "rb"))  # noqa: SIM115
    assert sum(1 for _ in reader.iter_messages()) == result["messages"]
    assert McapFile(fixed).scan().complete
