"""``laif bench recording``: recorder throughput without drops, replay timing, offline re-fusion speed.

- ``record_msgs_per_s`` / ``record_mb_per_s``: robot-state messages (about
  440 bytes each) published at a tried rate by a process of their own (as
  the robot bridge publishes them), recorded by a session of this process
  through an in-process router on loopback **with the Foxglove scene
  channels on** (``record_foxglove``), divided by the time from the first
  publication until the recorder had *written* the last one -- what the
  recorder sustains, not what its queue absorbs; the best tried rate whose
  every message is in the file. ``record_burst_msgs_per_s``: the same for an
  unpaced burst (the publisher blocking on congestion). ``record_rates``:
  each rate's counts (published, received, recorded, dropped) and times.
  ``record_writer_cpu_us_per_msg``: the writer path's CPU time per robot
  state (validation, MCAP record, scene), best of 5 -- the figure to compare
  across runs on a loaded machine.
- ``replay_timing_error_ms_p99``: a recording of 500 Hz robot states and
  15 Hz observations replayed at speed 1 into a subscriber: each message's
  receive time minus its recorded log time, less the median of that
  difference (the constant network latency); ``replay_lateness_ms_p99``:
  the publisher's own lateness against its schedule.
- ``fuse_s_per_repetition``: ``laif fuse`` on a synthetic session
  (:func:`synthetic_session`: the fusion service's own code driven in
  simulated time, 8 s repetitions, 500 Hz states, 15 Hz observations, some
  arriving late), per repetition, with ``fuse_identical`` saying whether
  every re-fused model is the live one bit for bit.
"""

from __future__ import annotations

import heapq
import io
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

from laif.common import keys
from laif.common.bus import Counters, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.covariance import project
from laif.common.geometry import matrix_to_quat_wxyz
from laif.common.messages import FingertipObservation, Message, ModelRecord, RobotState
from laif.common.recording.reader import McapFile
from laif.common.recording.writer import RecordingWriter
from laif.common.reference import ZED2_HD720_PINHOLE
from laif.common.scene import TablePath, circling_camera_pose
from laif.recording.recorder import McapRecorder
from laif.recording.replay import Replayer

_BLOCK = zenoh.CongestionControl.BLOCK  # like Bus.publisher: nothing is dropped on the way, so losses are ours


def robot_state(stamp_ns: int, t: float = 0.0) -> RobotState:
    """A robot state of the camera circling the pivot, ``t`` seconds into the motion."""
    position, rotation = circling_camera_pose(t)
    return RobotState(
        stamp_ns=stamp_ns,
        frame_id="base",
        joint_positions_rad=(0.1, -1.2, 1.3, -0.4, 0.5, 0.6),
        joint_velocities_rad_s=(0.01, -0.02, 0.03, -0.04, 0.05, 0.06),
        camera_position_m=tuple(position),
        camera_quat_wxyz=tuple(matrix_to_quat_wxyz(rotation)),
        mode="running",
    )


def observation(
    stamp_ns: int,
    t: float,
    state: RobotState,
    seq: int,
    rng: np.random.Generator,
    camera: str = "cam0",
    path_t: float | None = None,
) -> FingertipObservation:
    """A noisy observation of the table path's fingertip from the camera pose of ``state``."""
    position = np.array(state.camera_position_m)
    from laif.common.geometry import quat_wxyz_to_matrix

    rotation = quat_wxyz_to_matrix(np.array(state.camera_quat_wxyz))
    point = TablePath().position(np.array([t if path_t is None else path_t]))[0]
    point_c = rotation.T @ (point - position)
    u, v = project(point_c, ZED2_HD720_PINHOLE)
    u, v = float(u + rng.normal(0, 2.0)), float(v + rng.normal(0, 2.0))
    depth = float(point_c[2] + rng.normal(0, 0.01))
    return FingertipObservation(
        stamp_ns=stamp_ns,
        frame_id=f"{camera}_optical",
        camera=camera,
        seq=seq,
        hand_detected=True,
        hand_score=0.9,
        pixel_uv_px=(u, v),
        depth_m=depth,
        intrinsics=ZED2_HD720_PINHOLE,
    )


# -- a live session in simulated time ------------------------------------------------------------


class _CapturePublisher:
    def __init__(self, key: str, sink: list[tuple[str, Message]]) -> None:
        self.key, self.sink = key, sink

    def put(self, message: Message) -> None:
        self.sink.append((self.key, message))


class _OfflineBus:
    """What the fusion service needs of a bus, without Zenoh: publishers capture, subscriptions are driven."""

    def __init__(self, cell: str) -> None:
        self.cell = cell
        self.counters = Counters()
        self.published: list[tuple[str, Message]] = []

    def publisher(self, key: str, drop_when_congested: bool = False) -> _CapturePublisher:
        return _CapturePublisher(key, self.published)

    def subscribe(self, *_args: Any) -> None:
        pass

    def queryable(self, *_args: Any) -> None:
        pass


@dataclass
class SyntheticSession:
    """A recorded session whose live models are known: ``store_dir`` holds what the live service stored."""

    store_dir: Path
    repetitions: int
    late_arrivals: int
    messages: int
    records: list[ModelRecord] = field(default_factory=list)


def synthetic_session(
    output: str | Path | IO[bytes],
    store_dir: str | Path,
    reps: int = 2,
    duration_s: float = 2.0,
    cell: str = "synth",
    seed: int = 0,
    late_every: int = 4,
    late_latency_s: float = 0.06,
    record_late_arrivals: bool = True,
    recorder_delay_s: float = 0.0,
) -> SyntheticSession:
    """Run the real fusion service's code in simulated time and write what a recorder would have recorded.

    Robot states at 500 Hz arrive 1 ms after capture, observations at 15 Hz
    8 ms after capture -- every ``late_every``-th one ``late_latency_s``
    after (longer than the 30 ms lag: a late arrival). The operator starts
    each repetition, stops it ``duration_s`` later, and the service's worker
    steps every 5 ms. Every delivered message is written with its arrival
    time as log time, plus the service's events, its status after each
    repetition (with its decisions -- the late arrivals and the newest
    observation received -- unless ``record_late_arrivals`` is false, as in a
    recording made before they were listed) and each trained model, as ``laif
    record`` does. The recorder receives each observation ``recorder_delay_s``
    after fusion did (another subscriber: one received just before a stop may
    be logged after the stop event).
    """
    from laif.common.repetition import CameraMount
    from laif.services.fusion.service import FusionService
    from laif.services.fusion.settings import FusionSettings

    settings = FusionSettings(
        cell=cell,
        skill="curve",
        store_dir=Path(store_dir),
        lag_s=0.03,
        cameras=[CameraMount(name="cam0")],
        end={"at_model_duration": False, "on_data": False, "hand_lost_s": 0.0, "max_duration_s": 60.0},
    )
    bus = _OfflineBus(cell)
    service = FusionService(settings, bus)  # type: ignore[arg-type]
    service.start()
    service.state = "running"
    rng = np.random.default_rng(seed)
    base = 1_700_000_000_000_000_000
    gap_s = 0.6
    total_s = reps * (duration_s + gap_s) + 0.5
    agenda: list[tuple[int, int, str, Any]] = []  # (arrival ns, order, kind, payload)
    order = 0

    def push(at: int, kind: str, payload: Any) -> None:
        nonlocal order
        heapq.heappush(agenda, (at, order, kind, payload))
        order += 1

    states: dict[int, RobotState] = {}
    for k in range(int(total_s / 0.002)):
        stamp = base + k * 2_000_000
        states[k] = state = robot_state(stamp, k * 0.002)
        push(stamp + 1_000_000, "state", state)
    seq = 0
    for k in range(int(total_s * 15)):
        t = k / 15
        stamp = base + int(t * 1e9) + 300_000
        state = states[int((stamp - base) // 2_000_000)]
        latency = late_latency_s if late_every and seq % late_every == late_every - 1 else 0.008
        push(stamp + int(latency * 1e9), "obs", observation(stamp, t, state, seq, rng, path_t=t % duration_s))
        seq += 1
    for rep in range(reps):
        start = base + int((0.25 + rep * (duration_s + gap_s)) * 1e9)
        push(start, "start", None)
        push(start + int(duration_s * 1e9), "stop", None)
    for k in range(int(total_s / 0.005)):
        push(base + k * 5_000_000 + 2_500_000, "step", None)

    with RecordingWriter(output) as writer:
        writer.add_metadata(
            "laif.recording",
            {"software": "laif", "cell": cell, "keys": [f"laif/{cell}/**"], "kind": "synthetic session"},
        )
        status = service.status()
        writer.add_metadata(
            f"laif.service.{status.service}",
            {
                "service": status.service,
                "version": status.version,
                "state": status.state,
                "stamp_ns": str(status.stamp_ns),
                "settings": status.settings,
                "counters": status.counters,
            },
        )
        messages = 0
        state_key = keys.ROBOT_STATE.key(cell)
        obs_key = keys.FINGERTIP.key(cell, camera="cam0")
        trained: list[ModelRecord] = []
        while agenda:
            now, _, kind, payload = heapq.heappop(agenda)
            if kind == "state":
                service._on_state(payload)
                writer.write_message(state_key, payload, now)
            elif kind == "obs":
                service._on_observation(payload)
                push(now + int(recorder_delay_s * 1e9), "recorded obs", payload)
            elif kind == "recorded obs":
                writer.write_message(obs_key, payload, now)
            elif kind == "start":
                with service.lock:
                    service._start_locked(now, "operator")
            elif kind == "stop":
                with service.lock:
                    assert service.running is not None
                    service.running.stop_ns, service.running.stop_reason = now, "operator stop"
            else:
                service.step(now)
            messages += kind in ("state", "recorded obs")
            for key, message in bus.published:
                if key.endswith("/fusion/estimate"):
                    continue
                writer.write_message(key, message, now)
                messages += 1
                if getattr(message, "event", None) == "trained":
                    status = service.status()
                    if not record_late_arrivals:
                        status = status.model_copy(
                            update={
                                "details": {
                                    k: v
                                    for k, v in status.details.items()
                                    if k not in ("late_arrivals", "received_through_ns")
                                }
                            }
                        )
                    writer.write_message(keys.STATUS.key(cell, service=keys.Service.FUSION), status, now, kind="reply")
                    record = service.store.load("curve", message.repetition)  # type: ignore[attr-defined]
                    trained.append(record)
                    writer.write_message(
                        keys.MODEL.key(cell, skill="curve", repetition=record.repetition), record, now, kind="reply"
                    )
            bus.published.clear()
    late = sum(len(v) for v in service.late_arrivals.values())
    return SyntheticSession(Path(store_dir), reps, late, messages, trained)


# -- the benchmarks --------------------------------------------------------------------------------


def _publisher_main() -> None:
    """The throughput bench's publisher, a process of its own (as the robot bridge is): see :func:`_publish`."""
    endpoint, key, rate_hz, seconds, count = (
        sys.argv[1],
        sys.argv[2],
        float(sys.argv[3]),
        float(sys.argv[4]),
        int(sys.argv[5]),
    )
    with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
        publisher = session.declare_publisher(key, encoding="application/json", congestion_control=_BLOCK)
        deadline = time.monotonic() + 10.0
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        template = robot_state(time.time_ns())
        head, old = template.encode(), str(template.stamp_ns).encode()
        # Built beforehand, so the publisher's own cost is the put (this measures the recorder): stamped on the
        # schedule (a burst: 20 us apart), the scene draws on the data's clock.
        if rate_hz > 0:
            count = round(rate_hz * seconds)
        step_ns = int(1e9 / rate_hz) if rate_hz > 0 else 20_000
        start_ns = time.time_ns() + 200_000_000
        payloads = [head.replace(old, str(start_ns + i * step_ns).encode(), 1) for i in range(count)]
        published, began_ns = 0, time.time_ns()
        began = time.monotonic()
        put = publisher.put
        if rate_hz > 0:  # paced: the rate's messages, batches every 2 ms
            while published < count:
                due = min(count, int((time.monotonic() - began) * rate_hz) + 1)
                while published < due:
                    put(payloads[published])
                    published += 1
                time.sleep(0.002)
        else:  # unpaced burst
            for payload in payloads:
                put(payload)
            published = count
        print(
            json.dumps({"published": published, "began_ns": began_ns, "publish_s": time.monotonic() - began}),
            flush=True,
        )
        sys.stdin.readline()  # closing the session at once would drop what its queues still hold
        publisher.undeclare()


def _publish(endpoint: str, key: str, rate_hz: float, seconds: float, count: int) -> subprocess.Popen[str]:
    """Start the publisher process (robot states at ``rate_hz`` for ``seconds``, or a burst of ``count``)."""
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from laif.bench.recording import _publisher_main; _publisher_main()",
            endpoint,
            key,
            str(rate_hz),
            str(seconds),
            str(count),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )


def record_throughput(
    rates: list[float],
    seconds: float,
    foxglove: bool = True,
    recorder_class: type[McapRecorder] = McapRecorder,
    burst: int | None = None,
) -> dict[str, Any]:
    """For each rate: published vs recorded robot states through a router on loopback.

    The publisher is a process of its own (as the robot bridge is; in this one it would take the recorder's
    interpreter lock), the recorder a session of this process, through an in-process router. A rate's
    ``seconds`` run from its first publication until the recorder had *written* its last message (what the
    recorder sustains, not what its queue absorbs); a rate counts only if every published state is in the
    file. ``foxglove``: the recorder writes the Foxglove scene channels too (``laif record --foxglove``, the
    demo's recordings), drawn from the recorded robot states.
    """
    endpoint = free_loopback_endpoint()
    results: dict[str, Any] = {"rates": []}
    key = keys.ROBOT_STATE.key("bench")
    with router([endpoint]):
        settings = ZenohSettings(mode="client", connect=[endpoint])
        with open_session(settings) as recorder_session:
            for rate in [*rates, 0.0]:
                buffer = io.BytesIO()
                recorder = recorder_class(
                    recorder_session, buffer, cell="bench", query_services=False, foxglove=foxglove
                ).start()
                child = _publish(endpoint, key, rate, seconds, burst or int(max(rates) * seconds))
                try:
                    assert child.stdout is not None and child.stdin is not None
                    report = json.loads(child.stdout.readline())
                    published = report["published"]
                    deadline = time.monotonic() + 60.0
                    while recorder.stats.written < published and time.monotonic() < deadline:
                        time.sleep(0.0005)
                    elapsed = (time.time_ns() - report["began_ns"]) / 1e9  # until the recorder had written all
                    time.sleep(0.2)
                    child.stdin.write("\n")
                    child.stdin.flush()
                    child.wait(10.0)
                finally:
                    if child.poll() is None:
                        child.kill()
                        child.wait()
                stats = recorder.stop()
                raw = [m for m in McapFile(buffer.getvalue()).messages([key])]
                entry = {
                    "rate_hz": rate,
                    "published": published,
                    "recorded": len(raw),
                    "received": stats.received,
                    "dropped": stats.dropped_queue_full,
                    "seconds": elapsed,
                    "publish_seconds": report["publish_s"],
                    "msgs_per_s": published / elapsed,
                    "mb": sum(len(m.data) for m in raw) / 1e6,
                    "file_mb": len(buffer.getvalue()) / 1e6,
                    "scene_messages": sum(1 for _ in McapFile(buffer.getvalue()).messages(kinds=["viz"])),
                }
                results["rates"].append(entry)
    complete = [e for e in results["rates"] if e["rate_hz"] > 0 and e["recorded"] == e["published"]]
    best = max(complete, key=lambda e: e["msgs_per_s"], default=None)
    last = results["rates"][-1]
    results["record_msgs_per_s"] = best["msgs_per_s"] if best else 0.0
    results["record_mb_per_s"] = best["mb"] / best["seconds"] if best else 0.0
    results["record_burst_msgs_per_s"] = last["msgs_per_s"] if last["recorded"] == last["published"] else 0.0
    results["record_file_bytes_per_msg"] = best["file_mb"] * 1e6 / best["recorded"] if best else 0.0
    results["record_foxglove"] = foxglove
    return results


def writer_cpu(messages: int = 30_000, repeats: int = 5) -> dict[str, float]:
    """CPU time per message of the recorder's writer path (validation, the MCAP record, the scene), no Zenoh.

    The thread's CPU time, the best of ``repeats``: much less sensitive than the throughput to what else the
    machine runs (the throughput on a shared 2-core machine varies 2x from one run to the next).
    """
    from laif.viz.export import SceneChannels

    template = robot_state(time.time_ns())
    head, old = template.encode(), str(template.stamp_ns).encode()
    payloads = [head.replace(old, str(template.stamp_ns + i * 20_000).encode(), 1) for i in range(messages)]
    key = keys.ROBOT_STATE.key("bench")
    best = float("inf")
    for _ in range(repeats):
        recorder = McapRecorder(None, io.BytesIO(), cell="bench", query_services=False)  # type: ignore[arg-type]
        writer = recorder._writer = RecordingWriter(io.BytesIO())  # what start() sets up, without a session
        recorder._scene = SceneChannels(writer)
        began = time.thread_time()
        for i, payload in enumerate(payloads):
            recorder._write_sample(writer, i, key, payload, None)
        best = min(best, (time.thread_time() - began) / messages * 1e6)
    return {"record_writer_cpu_us_per_msg": best}


def pipeline_recording(seconds: float, cell: str = "bench") -> bytes:
    """A recording of ``seconds`` of 500 Hz robot states and 15 Hz observations (log time 1 ms after capture)."""
    buffer = io.BytesIO()
    rng = np.random.default_rng(0)
    base = time.time_ns()
    messages: list[tuple[int, str, Message]] = []
    seq = 0
    for k in range(int(seconds / 0.002)):
        stamp = base + k * 2_000_000
        state = robot_state(stamp, k * 0.002)
        messages.append((stamp + 1_000_000, keys.ROBOT_STATE.key(cell), state))
        if k % 33 == 0:
            messages.append(
                (
                    stamp + 8_000_000,
                    keys.FINGERTIP.key(cell, camera="cam0"),
                    observation(stamp, k * 0.002, state, seq, rng),
                )
            )
            seq += 1
    with RecordingWriter(buffer) as writer:
        for log_ns, key, message in sorted(messages, key=lambda m: m[0]):  # receive order, as recorded
            writer.write_message(key, message, log_ns)
    return buffer.getvalue()


def replay_timing(seconds: float) -> dict[str, float]:
    """Replay ``pipeline_recording`` at speed 1 into a subscriber; error of the receive times (ms)."""
    data = pipeline_recording(seconds)
    recorded = [m.log_time_ns for m in McapFile(data).messages()]
    endpoint = free_loopback_endpoint()
    received: list[int] = []
    with router([endpoint]):
        settings = ZenohSettings(mode="client", connect=[endpoint])
        with open_session(settings) as replay_session, open_session(settings) as subscriber_session:
            subscriber = subscriber_session.declare_subscriber(
                "laif/bench/**", lambda _s: received.append(time.monotonic_ns())
            )
            time.sleep(0.3)
            stats = Replayer(replay_session, data, speed=1.0).run()
            deadline = time.monotonic() + 2.0
            while len(received) < len(recorded) and time.monotonic() < deadline:
                time.sleep(0.01)
            subscriber.undeclare()
    n = min(len(received), len(recorded))
    # Receive time minus recorded log time, less the constant part (the network latency: the median).
    offset = np.array(received[:n]) - np.array(recorded[:n])
    error_ms = (offset - np.median(offset)) / 1e6
    summary = stats.summary()
    return {
        "replay_timing_error_ms_p50": float(np.percentile(np.abs(error_ms), 50)),
        "replay_timing_error_ms_p99": float(np.percentile(np.abs(error_ms), 99)),
        "replay_timing_error_ms_max": float(np.abs(error_ms).max()),
        "replay_lateness_ms_p99": summary["lateness_ms_p99"],
        "replay_messages": float(len(recorded)),
        "replay_received": float(len(received)),
    }


def fuse_speed(reps: int, duration_s: float) -> dict[str, Any]:
    from laif.recording.fuse import fuse

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "session.mcap"
        session = synthetic_session(path, Path(folder) / "live", reps=reps, duration_s=duration_s)
        began = time.perf_counter()
        result = fuse(path, Path(folder) / "fused")
        elapsed = time.perf_counter() - began
    trained = [r for r in result.repetitions if r.outcome == "trained"]
    return {
        "fuse_s_per_repetition": elapsed / max(1, len(trained)),
        "fuse_repetition_s": duration_s,
        "fuse_identical": bool(trained) and all(r.identical_to_live for r in trained),
        "fuse_late_arrivals": session.late_arrivals,
    }


def run(quick: bool = False) -> dict[str, Any]:
    seconds = 1.0 if quick else 3.0
    throughput = record_throughput(
        [5000.0, 20000.0, 50000.0] if quick else [10000.0, 20000.0, 35000.0, 50000.0, 60000.0, 75000.0], seconds
    )
    results: dict[str, Any] = {k: v for k, v in throughput.items() if k != "rates"}
    results["record_rates"] = throughput["rates"]
    results.update(writer_cpu())
    results.update(replay_timing(2.0 if quick else 5.0))
    results.update(fuse_speed(2 if quick else 3, 2.0 if quick else 8.0))
    return results
