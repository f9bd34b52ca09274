"""The recorder and the replay against a real router: the pipeline's rates without drops, every received state in
the file under load and at a stop, oversized payloads refused, the bounded queue, the recorded timing and filters,
what is not republished; and a recorded session re-fused offline into the live models (``laif fuse``)."""

from __future__ import annotations

import io
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from laif.bench.recording import (
    pipeline_recording,
    synthetic_session,
)
from laif.cli import main as laif_main
from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import CompressedImage, RobotState, ServiceStatus
from laif.common.recording import (
    McapFile,
    RecordingError,
)
from laif.common.samples import sample_messages
from laif.recording.fuse import fuse
from laif.recording.recorder import McapRecorder
from laif.recording.replay import Replayer
from laif.services.fusion.store import ModelStore
from support.bus import subscribed
from support.recording import CELL, paced, write_samples
from support.robot import circling_state
from support.waiting import wait_for

# -- recording live traffic ----------------------------------------------------------------------


def test_recorder_keeps_up_with_the_pipeline_rates_and_records_settings(
    tmp_path: Path, open_bus: Callable[[str], Bus]
) -> None:
    services = open_bus(CELL)
    status = ServiceStatus(
        stamp_ns=time.time_ns(),
        service="fusion",
        version="9.9",
        state="running",
        uptime_s=1.0,
        settings={"skill": "s", "lag_s": 0.03},
        details={},
    )
    services.queryable(keys.STATUS.key(CELL, service="fusion"), None, lambda _r, _s: status)
    recorder_bus = open_bus(CELL)
    path = tmp_path / "live.mcap"
    recorder = McapRecorder(recorder_bus.session, path, cell=CELL, flush_interval_s=0.2).start()
    publisher = open_bus(CELL)
    assert subscribed(publisher.session, keys.ROBOT_STATE.key(CELL))
    states = publisher.publisher(keys.ROBOT_STATE.key(CELL))
    fingertip = publisher.publisher(keys.FINGERTIP.key(CELL, camera="cam0"))
    template = sample_messages(covariance_ticks=5)["FingertipObservation"]
    published_obs: list[int] = []

    def observations() -> None:
        def put(i: int) -> None:
            fingertip.put(template.model_copy(update={"seq": i, "stamp_ns": time.time_ns()}))
            published_obs.append(i)

        paced(15.0, 3.0, put)

    thread = threading.Thread(target=observations)
    thread.start()
    sent = paced(500.0, 3.0, lambda i: states.put(circling_state(time.time_ns(), i * 0.002)))
    thread.join()
    publisher.session.put(keys.ROBOT_STATE.key(CELL), b'{"schema_version": 1}')  # invalid: counted, not written
    publisher.session.put(f"laif/{CELL}/experimental/thing", b'{"stamp_ns": 7, "x": 1}')  # unknown key: raw
    frame = CompressedImage.from_bytes(time.time_ns(), b"\xff\xd8 not really a jpeg")
    publisher.session.put(f"laif/{CELL}/perception/cam0/image", frame.encode())  # raw frames: Foxglove images
    assert wait_for(lambda: recorder.stats.received >= sent + len(published_obs) + 3), recorder.stats
    stats = recorder.stop()
    file = McapFile(path)
    counts: dict[str, int] = {}
    for message in file.messages():
        counts[message.topic] = counts.get(message.topic, 0) + 1
    # Seen once in CI under load: 1486 of 1500 states in the file -- paced() had sent 1486 (see its doc).
    assert counts[keys.ROBOT_STATE.key(CELL)] == sent == 1500 and stats.dropped_queue_full == 0, (
        counts,
        sent,
        stats.as_dict(),
        file.problems,
    )
    assert stats.received == stats.accounted() and stats.after_stop == 0 and stats.unwritten_at_stop == 0
    assert counts[keys.FINGERTIP.key(CELL, camera="cam0")] == len(published_obs) == 45
    assert stats.invalid == 1 and stats.invalid_by_key == {keys.ROBOT_STATE.key(CELL): 1}
    unknown = [m for m in file.messages([f"laif/{CELL}/experimental/**"])]
    assert len(unknown) == 1 and unknown[0].channel.schema_name == "" and unknown[0].publish_time_ns == 7
    [image] = list(file.messages([f"laif/{CELL}/perception/cam0/image"]))
    assert image.channel.schema_name == "foxglove.CompressedImage" and image.publish_time_ns == frame.stamp_ns
    service = file.metadata_dict("laif.service.fusion")
    assert service is not None and json.loads(service["settings"]) == {"skill": "s", "lag_s": 0.03}
    recording = file.metadata_dict("laif.recording")
    assert recording is not None and recording["version"] and json.loads(recording["keys"]) == [f"laif/{CELL}/**"]
    assert json.loads(file.metadata_dict("laif.recorder.stats")["invalid"]) == 1  # type: ignore[index]
    assert [m.decode().service for m in file.messages([keys.STATUS.pattern(CELL)])] == ["fusion"]
    # log time = receive time, publish time = capture stamp, received after captured
    assert all(0 <= m.log_time_ns - m.publish_time_ns < 1e9 for m in file.messages([keys.ROBOT_STATE.key(CELL)]))


def _numbered_states(session_bus: Bus, publisher_id: int, count: int) -> None:
    """``count`` robot states whose stamps number them (publisher ``publisher_id``), unpaced: a burst."""
    states = session_bus.publisher(keys.ROBOT_STATE.key(CELL))  # blocks on congestion: nothing lost on the way
    base = 1_700_000_000_000_000_000 + publisher_id * 1_000_000_000
    for i in range(count):
        states.put(circling_state(base + i, i * 0.002))


def _file_states(path: Path) -> dict[int, list[int]]:
    """Per publisher, the numbers of its states in the file, in file order."""
    numbers: dict[int, list[int]] = {}
    for message in McapFile(path).messages([keys.ROBOT_STATE.key(CELL)]):
        offset = message.decode().stamp_ns - 1_700_000_000_000_000_000
        numbers.setdefault(offset // 1_000_000_000, []).append(offset % 1_000_000_000)
    return numbers


def test_every_received_state_is_in_the_file_under_load(tmp_path: Path, open_bus: Callable[[str], Bus]) -> None:
    """Receipts against the file, exactly: three publishers bursting at once, the scene drawn, stop at once."""
    path = tmp_path / "load.mcap"
    recorder = McapRecorder(
        open_bus(CELL).session,
        path,
        cell=CELL,
        query_services=False,
        foxglove=True,
        flush_interval_s=0.05,
        chunk_size=16 * 1024,
    ).start()
    publishers = [open_bus(CELL) for _ in range(3)]
    assert all(subscribed(p.session, keys.ROBOT_STATE.key(CELL)) for p in publishers)
    per_publisher = 1500
    threads = [
        threading.Thread(target=_numbered_states, args=(bus, k, per_publisher)) for k, bus in enumerate(publishers)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    total = per_publisher * len(publishers)
    assert wait_for(lambda: recorder.stats.received >= total, 60.0), recorder.stats.as_dict()
    stats = recorder.stop()  # at once: whatever is still queued must be written before the file is closed
    numbers = _file_states(path)
    assert stats.received == total and stats.written == total and stats.accounted() == total, stats.as_dict()
    assert stats.dropped_queue_full == stats.oversized == stats.invalid == stats.errors == 0
    assert stats.after_stop == stats.unwritten_at_stop == 0
    assert {k: v for k, v in numbers.items()} == {k: list(range(per_publisher)) for k in range(len(publishers))}
    file = McapFile(path)
    assert file.scan().complete and any(c.kind == "viz" for c in file.channels.values())
    assert json.loads(file.metadata_dict("laif.recorder.stats")["written"]) == total  # type: ignore[index]


def test_a_stop_during_a_burst_loses_no_received_state(tmp_path: Path, open_bus: Callable[[str], Bus]) -> None:
    """The race at the stop: every sample the recorder accepted is in the file, whatever arrives after is not."""
    path = tmp_path / "stopped.mcap"
    recorder = McapRecorder(
        open_bus(CELL).session, path, cell=CELL, query_services=False, flush_interval_s=0.05
    ).start()
    publisher = open_bus(CELL)
    assert subscribed(publisher.session, keys.ROBOT_STATE.key(CELL))
    thread = threading.Thread(target=_numbered_states, args=(publisher, 0, 20_000))
    thread.start()
    assert wait_for(lambda: recorder.stats.received >= 2000, 30.0)
    stats = recorder.stop()  # mid-burst
    thread.join()
    [numbers] = _file_states(path).values()
    assert numbers == list(range(len(numbers)))  # a gap-free prefix: the states received before the stop
    assert len(numbers) == stats.written == stats.received == stats.accounted() >= 2000, stats.as_dict()
    assert stats.unwritten_at_stop == 0 and McapFile(path).scan().complete


def test_oversized_payloads_are_refused_per_key_with_the_topic_model(
    tmp_path: Path, open_bus: Callable[[str], Bus], caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "bounded.mcap"
    recorder = McapRecorder(
        open_bus(CELL).session, path, cell=CELL, query_services=False, unknown_max_payload_bytes=4096
    ).start()
    publisher = open_bus(CELL)
    assert subscribed(publisher.session, keys.ROBOT_STATE.key(CELL))
    state_key, thing_key = keys.ROBOT_STATE.key(CELL), f"laif/{CELL}/experimental/thing"
    good = circling_state(time.time_ns(), 0.0)
    huge = b'{"pad": "' + b"x" * RobotState.MAX_PAYLOAD_BYTES + b'"}'  # one byte over is enough; this is far over
    block = zenoh.CongestionControl.BLOCK  # session.put drops on congestion by default: a fragmented payload may go
    with caplog.at_level("WARNING", logger="laif.record"):
        for _ in range(3):
            publisher.session.put(state_key, huge, congestion_control=block)
        publisher.session.put(state_key, good.encode(), congestion_control=block)
        publisher.session.put(
            thing_key,
            b'{"stamp_ns": 7, "x": "' + b"y" * 5000 + b'"}',  # over the unknown bound
            congestion_control=block,
        )
        publisher.session.put(thing_key, b'{"stamp_ns": 8}', congestion_control=block)
        assert wait_for(lambda: recorder.stats.received >= 6), recorder.stats.as_dict()
        stats = recorder.stop()
    assert stats.oversized == 4 and stats.oversized_by_key == {state_key: 3, thing_key: 1}
    assert stats.written == 2 and stats.received == stats.accounted() == 6
    file = McapFile(path)
    assert [m.decode() for m in file.messages([state_key])] == [good]
    assert [m.publish_time_ns for m in file.messages([thing_key])] == [8]
    assert json.loads(file.metadata_dict("laif.recorder.stats")["oversized_by_key"]) == stats.oversized_by_key  # type: ignore[index]
    refused = [r.getMessage() for r in caplog.records if "exceeds" in r.getMessage()]
    assert len(refused) == 2 and any(state_key in m for m in refused)  # once per key (rate-limited)


def test_an_oversized_status_reply_is_not_recorded(
    tmp_path: Path, open_bus: Callable[[str], Bus], caplog: pytest.LogCaptureFixture
) -> None:
    services = open_bus(CELL)
    huge = b'{"pad": "' + b"x" * ServiceStatus.MAX_PAYLOAD_BYTES + b'"}'
    queryable = services.session.declare_queryable(
        keys.STATUS.key(CELL, service="fusion"), lambda query: query.reply(query.key_expr, huge)
    )
    try:
        path = tmp_path / "replies.mcap"
        with caplog.at_level("WARNING", logger="laif.record"):
            recorder = McapRecorder(open_bus(CELL).session, path, cell=CELL, query_timeout_s=1.0).start()
            assert wait_for(lambda: any("exceeds" in r.getMessage() for r in caplog.records), 10.0)
            stats = recorder.stop()
        assert stats.replies == 0 and not list(McapFile(path).messages([keys.STATUS.pattern(CELL)]))
    finally:
        queryable.undeclare()


def test_the_queue_to_the_writer_is_bounded_in_bytes(tmp_path: Path, open_bus: Callable[[str], Bus]) -> None:
    """A writer that cannot keep up costs counted drops, never unbounded memory."""
    path = tmp_path / "queue.mcap"
    payload = circling_state(time.time_ns(), 0.0).encode()
    recorder = McapRecorder(
        open_bus(CELL).session, path, cell=CELL, query_services=False, max_queue_bytes=10 * len(payload)
    )
    gate = threading.Event()
    original = recorder._write_sample
    recorder._write_sample = lambda *args: (gate.wait(30.0), original(*args))  # type: ignore[method-assign]
    recorder.start()
    publisher = open_bus(CELL)
    assert subscribed(publisher.session, keys.ROBOT_STATE.key(CELL))
    for i in range(50):
        publisher.session.put(
            keys.ROBOT_STATE.key(CELL),
            circling_state(1_700_000_000_000_000_000 + i, 0.0).encode(),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
    assert wait_for(lambda: recorder.stats.received >= 50), recorder.stats.as_dict()
    gate.set()
    stats = recorder.stop()
    assert stats.dropped_queue_full >= 39 and stats.written + stats.dropped_queue_full == 50, stats.as_dict()
    assert sum(1 for _ in McapFile(path).messages([keys.ROBOT_STATE.key(CELL)])) == stats.written


# -- replay ---------------------------------------------------------------------------------------


def test_replay_republishes_with_the_recorded_timing_and_filters(open_bus: Callable[[str], Bus]) -> None:
    data = pipeline_recording(1.0, cell=CELL)
    recorded = list(McapFile(data).messages())
    subscriber = open_bus(CELL)
    received: list[tuple[str, int, bytes]] = []
    subscriber.session.declare_subscriber(
        f"laif/{CELL}/**", lambda s: received.append((str(s.key_expr), time.monotonic_ns(), s.payload.to_bytes()))
    )
    replay_bus = open_bus(CELL)
    assert subscribed(replay_bus.session, keys.ROBOT_STATE.key(CELL))
    stats = Replayer(replay_bus.session, data, speed=1.0).run()
    assert wait_for(lambda: len(received) >= len(recorded))
    assert [(k, d) for k, _, d in received] == [(m.topic, m.data) for m in recorded]
    error_ms = [
        abs((r[1] - received[0][1]) - (m.log_time_ns - recorded[0].log_time_ns)) / 1e6
        for r, m in zip(received, recorded, strict=True)
    ]
    # It follows the recorded timing (the benchmark measures how closely: 2 ms p99 target), rather than
    # bursting: the median message is where the recording puts it within a loose, load-proof margin.
    assert sorted(error_ms)[len(error_ms) // 2] < 50.0
    assert stats.recorded_duration_s == pytest.approx(0.998, abs=0.01) and stats.duration_s >= 0.95

    received.clear()
    began = time.monotonic()
    Replayer(replay_bus.session, data, speed=0.0, key_exprs=[f"laif/{CELL}/perception/**"], start_s=0.5).run()
    expected = [
        m for m in recorded if m.topic.endswith("/fingertip") and m.log_time_ns >= recorded[0].log_time_ns + 500_000_000
    ]
    assert wait_for(lambda: len(received) >= len(expected))
    assert [d for _, _, d in received] == [m.data for m in expected]
    assert time.monotonic() - began < stats.recorded_duration_s  # as fast as possible, not in recorded time

    received.clear()
    Replayer(replay_bus.session, data, speed=0.0, end_s=0.01, restamp=True).run()
    assert wait_for(lambda: any(k.endswith("/robot/state") for k, _, _ in received))
    shifted = [RobotState.decode(d) for k, _, d in received if k.endswith("/robot/state")]
    assert shifted and abs(shifted[0].stamp_ns - time.time_ns()) < 2e9  # stamps now, not in the recording's past


def test_query_replies_and_robot_commands_are_not_republished(open_bus: Callable[[str], Bus]) -> None:
    buffer = io.BytesIO()
    write_samples(buffer, copies=1)
    subscriber = open_bus(CELL)
    received: list[str] = []
    subscriber.session.declare_subscriber(f"laif/{CELL}/**", lambda s: received.append(str(s.key_expr)))
    replay_session = open_bus(CELL).session
    assert subscribed(replay_session, keys.ROBOT_STATE.key(CELL))
    stats = Replayer(replay_session, buffer.getvalue(), speed=0.0).run()
    assert wait_for(lambda: len(received) >= stats.published)
    assert received and all(keys.topic_for_key(k) is not None for k in received)
    assert keys.TWIST.key(CELL) not in received and stats.skipped_commands == 1  # they would move a live robot
    received.clear()
    Replayer(replay_session, buffer.getvalue(), speed=0.0, commands=True).run()
    assert wait_for(lambda: keys.TWIST.key(CELL) in received)


# -- fuse -----------------------------------------------------------------------------------------


def test_fuse_reproduces_the_live_models_bit_for_bit_including_late_arrivals(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session = synthetic_session(tmp_path / "session.mcap", tmp_path / "live", reps=2, duration_s=1.5)
    assert session.late_arrivals > 0  # some observations did arrive after their ticks were fused
    assert laif_main(["fuse", str(tmp_path / "session.mcap"), "-o", str(tmp_path / "fused"), "--check", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert [r["identical_to_live"] for r in result["repetitions"]] == [True, True]
    assert all(r["late_arrivals"] > 0 and r["late_arrivals_recorded"] for r in result["repetitions"])
    for rep in (1, 2):
        live = tmp_path / "live" / "curve" / f"rep_{rep:04d}.json"
        assert (tmp_path / "fused" / "curve" / live.name).read_bytes() == live.read_bytes()
    # Without the late arrivals the offline run would decide differently: the record matters.
    blind = synthetic_session(
        tmp_path / "blind.mcap", tmp_path / "live_blind", reps=1, duration_s=1.5, record_late_arrivals=False
    )
    outcome = fuse(tmp_path / "blind.mcap", tmp_path / "fused_blind")
    assert blind.late_arrivals > 0 and outcome.repetitions[0].identical_to_live is False
    assert any("assuming no observation arrived late" in w for w in outcome.warnings)
    # The store must be new; overridden settings give another model (and --check says so).
    with pytest.raises(RecordingError, match="already holds"):
        fuse(tmp_path / "session.mcap", tmp_path / "fused")
    settings = tmp_path / "fusion.toml"
    settings.write_text('skill = "curve"\n[[cameras]]\nname = "cam0"\n[camera_model]\nsigma_depth_m = 0.05\n')
    assert (
        laif_main(
            [
                "fuse",
                str(tmp_path / "session.mcap"),
                "-o",
                str(tmp_path / "other"),
                "--settings",
                str(settings),
                "--check",
            ]
        )
        == 1
    )
    assert "DIFFERS" in capsys.readouterr().out
    assert ModelStore(tmp_path / "other").repetitions("curve") == [1, 2]


def test_fuse_takes_what_fusion_received_not_what_the_recorder_logged_before_the_stop(tmp_path: Path) -> None:
    """The recorder is another subscriber: an observation fusion fused just before the stop may be logged after
    the stop event. The status's ``received_through_ns`` keeps the replay exact; a recording without it (made
    before it was listed) decides by the log order and, here, differs."""
    delayed = dict(reps=2, duration_s=1.5, recorder_delay_s=0.05)
    synthetic_session(tmp_path / "session.mcap", tmp_path / "live", **delayed)  # type: ignore[arg-type]
    outcome = fuse(tmp_path / "session.mcap", tmp_path / "fused")
    assert [r.identical_to_live for r in outcome.repetitions] == [True, True]
    synthetic_session(tmp_path / "old.mcap", tmp_path / "live_old", record_late_arrivals=False, **delayed)  # type: ignore[arg-type]
    old = fuse(tmp_path / "old.mcap", tmp_path / "fused_old")
    assert False in [r.identical_to_live for r in old.repetitions]
