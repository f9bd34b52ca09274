"""The fusion service: tick-grid fusion, pose interpolation, training, the model store over Zenoh."""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh

from laif.bench.store_faults import unwritable, unwritable_unavailable_reason
from laif.common import keys
from laif.common.alignment import model_at_phase
from laif.common.bus import Bus, QueryFailed, ZenohSettings
from laif.common.errors import SettingsError
from laif.common.messages import (
    CommandReply,
    FingertipObservation,
    FusionEstimate,
    ModelIndex,
    ModelRecord,
    RepetitionCommand,
    RepetitionEvent,
    RobotState,
    ServiceStatus,
)
from laif.common.model import prior_from_record
from laif.common.scene import TablePath, circling_camera_pose
from laif.common.service import run_service
from laif.common.settings import ModelSettings
from laif.services.fusion.service import FusionService
from laif.services.fusion.settings import FusionSettings
from laif.services.fusion.store import ModelStore
from support.bus import alive_tokens, subscribed
from support.camera import observation_of
from support.robot import circling_state
from support.services import ServiceThread
from support.waiting import wait_for

START_NS = 1_700_000_000_000_000_000


def state_at(t: float) -> RobotState:
    """The robot state ``t`` seconds after START_NS into the circling camera motion."""
    return circling_state(START_NS + int(t * 1e9), t)


def observe(t: float, point: np.ndarray, camera: str = "camera", depth_offset: float = 0.0) -> FingertipObservation:
    """An exact observation of ``point`` from the circling camera's pose at ``t`` (optionally a depth error)."""
    return observation_of(
        point, *circling_camera_pose(t), START_NS + int(t * 1e9), camera=camera, depth_offset_m=depth_offset
    )


# --- the service through a real router -------------------------------------------------------


def command(bus: Bus, action: str, skill: str = "curve") -> CommandReply:
    [reply] = bus.query(
        keys.REPETITION_COMMAND.key("fusiontest"),
        CommandReply,
        RepetitionCommand(stamp_ns=time.time_ns(), action=action, skill=skill),
    )
    return reply


@pytest.fixture()
def fusion_service(tmp_path: Path, client_settings: ZenohSettings):  # type: ignore[no-untyped-def]
    settings = FusionSettings(
        cell="fusiontest",
        skill="curve",
        store_dir=tmp_path / "models",
        zenoh=client_settings,
        end={"max_duration_s": 5.0, "hand_lost_s": 0.0, "at_model_duration": False, "on_data": False},
    )  # the operator (the test) ends each repetition
    service = ServiceThread(FusionService, settings)
    yield settings
    assert service.stop() == 0


def run_live_repetition(
    bus: Bus, events: queue.Queue[RepetitionEvent], duration_s: float, depth_offset: float = 0.0
) -> int:
    """Start, stream states and observations in real time for ``duration_s``, stop; returns the repetition."""
    reply = command(bus, "start")
    assert reply.ok, reply.message
    started = events.get(timeout=5.0)
    assert started.event == "started"
    stream(bus, started, duration_s, depth_offset)
    assert command(bus, "stop").ok
    assert events.get(timeout=5.0).event == "stopped"
    trained = events.get(timeout=10.0)
    assert trained.event == "trained" and trained.stats is not None
    return trained.repetition


def stream(bus: Bus, started: RepetitionEvent, duration_s: float, depth_offset: float = 0.0) -> None:
    """Robot states every 2 ms and observations every 50 ms of the repetition ``started``, in real time."""
    states, observations = (
        bus.publisher(keys.ROBOT_STATE.key(bus.cell)),
        bus.publisher(keys.FINGERTIP.key(bus.cell, camera="camera")),
    )
    path = TablePath(duration_s=duration_s)
    t0 = time.monotonic()
    next_observation = 0.0
    while (elapsed := time.monotonic() - t0) < duration_s:
        t = (started.stamp_ns - START_NS) / 1e9 + elapsed
        states.put(state_at(t))
        if elapsed >= next_observation:
            observations.put(observe(t, path.position(np.array([elapsed]))[0], depth_offset=depth_offset))
            next_observation += 0.05
        time.sleep(0.002)  # the robot state's period


def test_service_runs_repetitions_stores_models_and_serves_them(
    fusion_service: FusionSettings, open_bus: Callable[[str], Bus]
) -> None:
    bus, events = _event_bus(open_bus)
    trained: list[RepetitionEvent] = []
    bus.subscribe(
        keys.REPETITION_EVENT.key("fusiontest"),
        RepetitionEvent,
        lambda e: trained.append(e) if e.event == "trained" else None,
    )
    assert wait_for(lambda: _answers(bus))

    assert not command(bus, "stop").ok  # nothing is running
    assert not command(bus, "start", skill="other").ok
    assert run_live_repetition(bus, events, 1.5, depth_offset=0.05) == 1
    assert run_live_repetition(bus, events, 1.5) == 2

    # The enough-repetitions cue: the improvement on the previous repetition and the camera's motion (the
    # circling camera moves 0.35 m x 0.2 rad/s and turns 0.2 rad/s while the states stream, 1.5 s).
    assert wait_for(lambda: len(trained) == 2)
    first_cue, second_cue = (e.progress for e in trained)
    assert first_cue is not None and second_cue is not None
    assert first_cue.det_P_improvement is None and first_cue.size_improvement is None and not first_cue.enough
    ratio = trained[1].stats.mean_det_P / trained[0].stats.mean_det_P  # type: ignore[union-attr]
    assert second_cue.det_P_improvement == pytest.approx(1.0 - ratio)
    assert second_cue.size_improvement == pytest.approx(1.0 - ratio ** (1 / 6))
    assert second_cue.enough == (second_cue.size_improvement < fusion_service.enough_size_improvement)
    for cue in (first_cue, second_cue):
        assert cue.camera_travel_m == pytest.approx(0.35 * 0.2 * 1.5, rel=0.1)
        assert cue.camera_rotation_rad == pytest.approx(0.2 * 1.5, rel=0.1)

    [index] = bus.query(keys.MODEL_INDEX.key("fusiontest"), ModelIndex)
    assert [(e.skill, e.repetition) for e in index.entries] == [("curve", 1), ("curve", 2)]
    [first] = bus.query(keys.MODEL.key("fusiontest", skill="curve", repetition=1), ModelRecord)
    [second] = bus.query(keys.MODEL.key("fusiontest", skill="curve", repetition=2), ModelRecord)
    assert first.stats.measured_ticks > 0.5 * first.stats.ticks
    # Repetition 2 fuses against repetition 1's model: its covariance is smaller wherever both were measured.
    n = min(len(first.covariances_m2), len(second.covariances_m2))
    det_1 = np.linalg.det(np.array(first.covariances_m2[:n]))
    det_2 = np.linalg.det(np.array(second.covariances_m2[:n]))
    assert np.median(det_2 / det_1) < 1.0
    with pytest.raises(QueryFailed, match="curve"):
        bus.query(keys.MODEL.key("fusiontest", skill="curve", repetition=9), ModelRecord)

    assert command(bus, "start").ok
    assert events.get(timeout=5.0).event == "started"
    assert command(bus, "abort").ok
    aborted = events.get(timeout=5.0)
    assert aborted.event == "aborted" and aborted.repetition == 3
    [index] = bus.query(keys.MODEL_INDEX.key("fusiontest"), ModelIndex)
    assert len(index.entries) == 2


def _event_bus(open_bus: Callable[[str], Bus]) -> tuple[Bus, queue.Queue[RepetitionEvent]]:
    """A client bus of the test cell and a queue of every repetition event on it."""
    bus = open_bus("fusiontest")
    events: queue.Queue[RepetitionEvent] = queue.Queue()
    bus.subscribe(keys.REPETITION_EVENT.key("fusiontest"), RepetitionEvent, events.put)
    return bus, events


def _answers(bus: Bus) -> bool:
    try:
        bus.query(keys.MODEL_INDEX.key("fusiontest"), ModelIndex, timeout_s=0.5)
    except QueryFailed:
        return False
    return True


def test_service_ends_a_repetition_at_its_maximum_duration(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    settings = FusionSettings(
        cell="fusiontest",
        skill="curve",
        store_dir=tmp_path / "models",
        zenoh=client_settings,
        end={"max_duration_s": 0.3, "hand_lost_s": 0.0},
    )
    service = ServiceThread(FusionService, settings)
    try:
        bus, events = _event_bus(open_bus)
        assert wait_for(lambda: _answers(bus))
        assert command(bus, "start").ok
        assert events.get(timeout=5.0).event == "started"
        stopped = events.get(timeout=5.0)
        assert stopped.event == "stopped" and stopped.reason == "maximum duration reached"
        # Nothing was observed, yet the repetition is learned: the model is the prior's prediction.
        trained = events.get(timeout=5.0)
        assert trained.event == "trained" and trained.stats.measured_ticks == 0
    finally:
        assert service.stop() == 0


def _service_events(bus: Bus, cell: str) -> tuple[queue.Queue[RepetitionEvent], zenoh.Subscriber[None]]:
    """The fusion service's events only: not the ones this test publishes on the same key (a recording)."""
    events: queue.Queue[RepetitionEvent] = queue.Queue()
    subscriber = bus.session.declare_subscriber(
        keys.REPETITION_EVENT.key(cell),
        lambda sample: events.put(RepetitionEvent.decode(sample.payload.to_bytes())),
        allowed_origin=zenoh.Locality.REMOTE,
    )
    return events, subscriber


def _status(bus: Bus, cell: str = "fusiontest", timeout_s: float = 10.0) -> ServiceStatus:
    """The fusion service's status, asking again while its queryable is not declared yet (it is declared
    once ``start`` has returned, a moment after what the start reported) or the machine is too busy."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            [status] = bus.query(keys.STATUS.key(cell, service="fusion"), ServiceStatus)
            return status
        except QueryFailed:
            if time.monotonic() > deadline:
                raise


def _alive(bus: Bus, cell: str = "fusiontest") -> bool:
    return bool(alive_tokens(bus.session, keys.ALIVE.key(cell, service="fusion"), 1.0))


def test_repetitions_too_short_to_train_are_aborted_with_the_reason_and_the_service_keeps_running(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    """Exact tick counts: the service follows replayed events on the robot-state clock (follow_events)."""
    cell = "shorttest"
    settings = FusionSettings(
        cell=cell, skill="curve", store_dir=tmp_path / "models", zenoh=client_settings, follow_events=True
    )
    service = ServiceThread(FusionService, settings)
    bus = open_bus(cell)
    events, subscriber = _service_events(bus, cell)
    try:
        assert wait_for(lambda: _alive(bus, cell))
        states, recording = bus.publisher(keys.ROBOT_STATE.key(cell)), bus.publisher(keys.REPETITION_EVENT.key(cell))
        tick_ns = 2_000_000
        start_ns = START_NS
        for ticks in (1, 2, 5, 20, 21):
            # Tick k is at start + k * tick: a stop at tick ticks - 1 makes a repetition of exactly `ticks` ticks.
            stop_ns = start_ns + (ticks - 1) * tick_ns
            for stamp in range(start_ns - 20 * tick_ns, start_ns, tick_ns):
                states.put(state_at((stamp - START_NS) / 1e9))
            recording.put(RepetitionEvent(stamp_ns=start_ns, skill="curve", repetition=1, event="started"))
            for stamp in range(start_ns, stop_ns + 1, tick_ns):
                states.put(state_at((stamp - START_NS) / 1e9))
            recording.put(
                RepetitionEvent(stamp_ns=stop_ns, skill="curve", repetition=1, event="stopped", reason="replayed stop")
            )
            for stamp in range(stop_ns + tick_ns, stop_ns + 60 * tick_ns, tick_ns):  # past the 30 ms lag
                states.put(state_at((stamp - START_NS) / 1e9))
            started = events.get(timeout=10.0)
            assert started.event == "started" and started.stamp_ns == start_ns
            outcome = events.get(timeout=10.0)
            if ticks < 21:
                assert outcome.event == "aborted", outcome
                assert outcome.reason == (
                    f"replayed stop: too short to learn: {ticks} ticks of 2 ms, training a "
                    "DMP needs at least 21 ticks (0.04 s)"
                )
                # Nothing was stored: the next repetition is numbered the same.
                assert outcome.repetition == started.repetition == 1
            else:
                assert (outcome.event, outcome.stamp_ns) == ("stopped", stop_ns)
                trained = events.get(timeout=10.0)
                assert trained.event == "trained" and trained.stats is not None and trained.stats.ticks == 21
            start_ns = stop_ns + 10**9
        status = _status(bus, cell)
        assert status.state == "running" and status.details["stored"] == {"curve": [1]}
        assert _alive(bus, cell)
        assert ModelStore(tmp_path / "models").load("curve", 1).stats.ticks == 21
    finally:
        subscriber.undeclare()
        assert service.stop() == 0


def test_a_repetition_stopped_at_once_is_aborted_and_the_next_one_trains(
    fusion_service: FusionSettings, open_bus: Callable[[str], Bus]
) -> None:
    """The issue's case live: start and stop a few ms apart (training raised ValueError and fusion exited)."""
    bus, events = _event_bus(open_bus)
    assert wait_for(lambda: _answers(bus))
    assert command(bus, "start").ok
    assert command(bus, "stop").ok
    assert events.get(timeout=5.0).event == "started"
    aborted = events.get(timeout=5.0)
    assert aborted.event == "aborted" and "too short to learn" in aborted.reason and "at least 21" in aborted.reason
    assert _status(bus).state == "running"
    assert run_live_repetition(bus, events, 0.5) == 1


@pytest.mark.parametrize("where", ["training", "fusing"])
def test_an_error_in_the_worker_aborts_the_repetition_and_the_service_keeps_running(
    where: str, tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    fail = threading.Event()
    fail.set()

    class Faulty(FusionService):
        """A bug injected into training (at the repetition's end) or into fusing a tick (in the worker's step)."""

        def _train(self, running, stop_ns):  # type: ignore[no-untyped-def]
            if where == "training" and fail.is_set():
                raise RuntimeError("injected training bug")
            return super()._train(running, stop_ns)

        def start(self) -> None:
            super().start()
            lookup = self.pose_at

            def faulty_lookup(camera, stamp_ns):  # type: ignore[no-untyped-def]
                if where == "fusing" and fail.is_set():
                    raise RuntimeError("injected fusing bug")
                return lookup(camera, stamp_ns)

            self.pose_at = faulty_lookup

    settings = FusionSettings(
        cell="fusiontest",
        skill="curve",
        store_dir=tmp_path / "models",
        zenoh=client_settings,
        end={"max_duration_s": 5.0, "hand_lost_s": 0.0, "at_model_duration": False, "on_data": False},
    )
    service = ServiceThread(Faulty, settings)
    try:
        bus, events = _event_bus(open_bus)
        assert wait_for(lambda: _answers(bus))
        assert command(bus, "start").ok
        started = events.get(timeout=5.0)
        stream(bus, started, 0.3)
        if where == "training":
            assert command(bus, "stop").ok
            assert events.get(timeout=5.0).event == "stopped"
        else:
            assert not command(bus, "stop").ok  # aborted while it ran: nothing is running any more
        aborted = events.get(timeout=5.0)
        assert aborted.event == "aborted" and aborted.repetition == started.repetition
        assert aborted.reason == f"internal error: RuntimeError: injected {where} bug"
        status = _status(bus)
        assert status.state == "running" and status.counters["worker_errors"] == 1
        assert not (tmp_path / "models" / ".running-curve.json").exists()
        fail.clear()
        assert run_live_repetition(bus, events, 0.5) == 1
    finally:
        assert service.stop() == 0


# --- the model store: unwritable, failing mid-run, bad files ---------------------------------


def _skip_without_unwritable(folder: Path) -> None:
    reason = unwritable_unavailable_reason(folder)
    if reason is not None:
        pytest.skip(reason)


@pytest.mark.parametrize("how", ["under a file", "unwritable store", "unwritable skill folder"])
def test_fusion_refuses_to_start_on_a_store_it_cannot_write(
    how: str, tmp_path: Path, client_settings: ZenohSettings, caplog: pytest.LogCaptureFixture
) -> None:
    refused: Path
    fault: contextlib.AbstractContextManager[object] = contextlib.nullcontext()
    if how == "under a file":
        blocker = tmp_path / "blocker"
        blocker.write_text("a file where a folder should be")
        store_dir = refused = blocker / "models"
    else:
        _skip_without_unwritable(tmp_path)
        store_dir = tmp_path / "models"
        refused = store_dir if how == "unwritable store" else store_dir / "curve"
        refused.mkdir(parents=True)
        fault = unwritable(refused)
    settings = FusionSettings(cell="fusiontest", skill="curve", store_dir=store_dir, zenoh=client_settings)
    with fault, caplog.at_level(logging.ERROR), pytest.raises(SettingsError) as info:
        run_service(FusionService, settings, threading.Event())
    message = str(info.value)
    assert message.startswith(
        f"setting fusion.store_dir = '{store_dir}': the model store cannot be written: {refused}: "
    ), message
    assert "shutdown after a failure failed too" not in caplog.text  # the cleanup no longer hides the error


def test_a_deeply_nested_file_in_the_store_is_refused_and_fusion_starts(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    bad = tmp_path / "models" / "curve" / "rep_0001.json"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"[" * 100_000 + b"]" * 100_000)  # raised RecursionError and stopped fusion from starting
    service = ServiceThread(
        FusionService,
        FusionSettings(cell="fusiontest", skill="curve", store_dir=tmp_path / "models", zenoh=client_settings),
    )
    try:
        bus = open_bus("fusiontest")
        assert wait_for(lambda: _alive(bus))
        status = _status(bus)
        assert status.state == "running"
        assert status.details["store_problems"] == [f"{bad}: JSON nested too deeply to parse (not a model store file)"]
        assert "started repetition 2" in command(bus, "start").message  # the refused file keeps its number
    finally:
        assert service.stop() == 0


def test_a_store_failing_mid_run_keeps_the_model_served_and_writes_it_when_it_recovers(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    _skip_without_unwritable(tmp_path)
    root = tmp_path / "models"
    settings = FusionSettings(
        cell="fusiontest",
        skill="curve",
        store_dir=root,
        zenoh=client_settings,
        end={"max_duration_s": 5.0, "hand_lost_s": 0.0, "at_model_duration": False, "on_data": False},
        store_retry_s=0.2,
    )
    service = ServiceThread(FusionService, settings)
    try:
        bus, events = _event_bus(open_bus)
        estimates: list[FusionEstimate] = []
        bus.subscribe(keys.ESTIMATE.key("fusiontest"), FusionEstimate, estimates.append)
        assert wait_for(lambda: _answers(bus))
        assert run_live_repetition(bus, events, 0.5) == 1

        with unwritable(root / "curve"):
            assert run_live_repetition(bus, events, 0.5) == 2
            failed = events.get(timeout=5.0)
            assert failed.event == "store_failed" and failed.repetition == 2
            assert failed.reason.startswith(
                "not stored; the model is kept in memory and served, and written again every 0.2 s: model store file "
            )
            assert "rep_0002.json: cannot write" in failed.reason
            status = _status(bus)
            assert status.state == "running" and _alive(bus)
            assert [w["repetition"] for w in status.details["pending_writes"]] == [2]
            assert status.details["store_failures"] >= 1 and status.details["stored"] == {"curve": [1]}
            # Served as if stored: the viewpoint's and the next repetition's model.
            [served] = bus.query(keys.MODEL.key("fusiontest", skill="curve", repetition=2), ModelRecord)
            assert served.stats == failed.stats
            [index] = bus.query(keys.MODEL_INDEX.key("fusiontest"), ModelIndex)
            assert [e.repetition for e in index.entries] == [1, 2]
            # A crash now would report the unstored model lost at the next start.
            assert json.loads((root / ".running-curve.json").read_text())["unstored"] == [2]

            estimates.clear()
            assert run_live_repetition(bus, events, 0.5) == 3  # numbered after the unstored one...
            assert events.get(timeout=5.0).event == "store_failed"
            prior = prior_from_record(served, ModelSettings())
            third = [e for e in estimates if e.repetition == 3]
            assert third
            for estimate in third:  # ...and fused against its model, at the estimated phase
                assert estimate.phase_s is not None and estimate.phase_std_s is not None
                x1, Q = model_at_phase(
                    prior.x1,
                    prior.Q,
                    np.array([estimate.phase_s]),  # type: ignore[arg-type]
                    np.array([estimate.phase_std_s]),
                    settings.model.tick_s,
                )
                np.testing.assert_allclose(estimate.prediction_m, x1[0], atol=1e-12)
                np.testing.assert_allclose(estimate.model_covariance_m2, Q[0], rtol=1e-9, atol=1e-15)
            assert not (root / "curve" / "rep_0002.json").exists()
            assert [w["repetition"] for w in _status(bus).details["pending_writes"]] == [2, 3]

        assert wait_for(lambda: not _status(bus).details["pending_writes"], 5.0)
        status = _status(bus)
        assert status.details["stored"] == {"curve": [1, 2, 3]} and status.details["store_failures"] >= 2
        on_disk = ModelStore(root)
        assert on_disk.repetitions("curve") == [1, 2, 3] and on_disk.problems == []
        assert on_disk.load("curve", 2).encode() == served.encode()
        assert not (root / ".running-curve.json").exists()
        assert run_live_repetition(bus, events, 0.5) == 4
        assert ModelStore(root).repetitions("curve") == [1, 2, 3, 4]
    finally:
        assert service.stop() == 0


def test_a_restart_reports_the_models_a_previous_process_could_not_store_lost(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    root = tmp_path / "models"
    root.mkdir()
    # What a fusion process that died with repetition 3 unstored (and 4 running) leaves behind.
    (root / ".running-curve.json").write_text(
        json.dumps({"skill": "curve", "repetition": 4, "unstored": [3], "pid": 999999})
    )
    bus, events = _event_bus(open_bus)
    assert subscribed(open_bus("fusiontest").session, keys.REPETITION_EVENT.key("fusiontest"))  # before the reports
    service = ServiceThread(
        FusionService, FusionSettings(cell="fusiontest", skill="curve", store_dir=root, zenoh=client_settings)
    )
    try:
        reported = [events.get(timeout=10.0), events.get(timeout=5.0)]
        assert [(e.repetition, e.event) for e in reported] == [(4, "aborted"), (3, "aborted")]
        assert reported[1].reason.startswith("lost: the fusion service (pid 999999) ended before the store could")
        assert wait_for(lambda: _alive(bus))
        status = _status(bus)
        assert status.details["interrupted_repetitions"] == [4] and status.details["lost_repetitions"] == [3]
        assert not (root / ".running-curve.json").exists()
    finally:
        assert service.stop() == 0


# --- a restart after a crash, the clock offset of a probed service -------------------------------------


def test_a_restarted_fusion_reports_the_interrupted_repetition_aborted(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    store = tmp_path / "models"
    store.mkdir()
    # What a fusion process killed during repetition 4 leaves behind.
    (store / ".running-curve.json").write_text(json.dumps({"skill": "curve", "repetition": 4, "pid": 999999}))
    bus = open_bus("marker")
    events: list[RepetitionEvent] = []
    bus.subscribe(keys.REPETITION_EVENT.key("marker"), RepetitionEvent, events.append)
    assert subscribed(open_bus("marker").session, keys.REPETITION_EVENT.key("marker"))  # before the report
    settings = FusionSettings(cell="marker", skill="curve", store_dir=store, zenoh=client_settings)
    with ServiceThread(FusionService, settings) as service:
        assert wait_for(lambda: bool(events))
        assert [(e.repetition, e.event) for e in events] == [(4, "aborted")]
        assert "interrupted" in events[0].reason
        assert not (store / ".running-curve.json").exists()
        assert _status(bus, "marker").details["interrupted_repetitions"] == [4]
    assert service.exit_code == 0


def test_fusion_measures_the_clock_offset_of_a_probed_service(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    bus = open_bus("clock")
    offset_ns = 40_000_000  # the other host's clock is 40 ms ahead

    def status(_request: object, _selector: object) -> ServiceStatus:
        return ServiceStatus(
            stamp_ns=time.time_ns() + offset_ns, service="perception", version="x", state="running", uptime_s=1.0
        )

    bus.queryable(keys.STATUS.key("clock", service="perception"), None, status)
    settings = FusionSettings(
        cell="clock",
        skill="curve",
        store_dir=tmp_path / "models",
        zenoh=client_settings,
        clock_probe=["perception"],
        clock_probe_interval_s=0.2,
        max_clock_offset_ms=5.0,
    )

    def probed_three_times() -> bool:
        try:
            offsets = _status(bus, "clock").details["clock_offsets"].get("perception", {})
        except QueryFailed:  # not up yet
            return False
        return offsets.get("probes", 0) >= 3

    with ServiceThread(FusionService, settings) as service:
        assert wait_for(probed_three_times, 10.0, poll_s=0.2)
        reply = _status(bus, "clock")
        offsets = reply.details["clock_offsets"]["perception"]
        assert abs(offsets["offset_ms"] - 40.0) <= offsets["uncertainty_ms"] + 1.0
        assert reply.counters.get("clock_offset_exceeded", 0) >= 1  # 40 ms > max_clock_offset_ms: logged
    assert service.exit_code == 0


def test_observations_stamped_in_the_future_are_refused_and_counted(
    fusion_service: FusionSettings, open_bus: Callable[[str], Bus]
) -> None:
    """As the robot bridge refuses commands (one check, laif.common.stamps): only the future is refused."""
    bus = open_bus("fusiontest")
    assert wait_for(lambda: _answers(bus))
    observations = bus.publisher(keys.FINGERTIP.key("fusiontest", camera="camera"))
    point = TablePath().position(np.array([0.0]))[0]
    for ahead_s in (2.0, 60.0, 100 * 365 * 86_400.0):  # beyond max_future_stamp_s = 0.5
        future = observe(0.0, point).model_copy(update={"stamp_ns": time.time_ns() + int(ahead_s * 1e9)})
        observations.put(future)
    observations.put(observe(0.0, point))  # stamped in 2023: an old observation is not refused
    observations.put(observe(0.0, point).model_copy(update={"stamp_ns": time.time_ns()}))
    assert wait_for(lambda: _status(bus).counters.get("future_observations", 0) == 3), _status(bus).counters
    counters = _status(bus).counters
    assert counters["future_observations"] == 3 and counters["received"] >= 5


def test_the_follow_queue_is_bounded_and_waits_for_room_rather_than_dropping(open_bus: Callable[[str], Bus]) -> None:
    """Follow mode's determinism: every message, in order, however far behind the worker is; memory bounded."""
    from laif.services.fusion.follow import FollowedMessages

    cell = "followq"
    bus = open_bus(cell)
    followed = FollowedMessages(bus, cell, logging.getLogger("test.follow"), max_messages=5, block_s=30.0)
    try:
        publisher = open_bus(cell)
        assert subscribed(publisher.session, keys.ROBOT_STATE.key(cell))
        sent = [state_at(k * 0.002) for k in range(60)]
        states = publisher.publisher(keys.ROBOT_STATE.key(cell))
        publisher.session.put(f"laif/{cell}/perception/cam0/image", b"x" * 100_000)  # not followed: never copied
        publisher.session.put(
            keys.ROBOT_STATE.key(cell),
            b"{" + b" " * RobotState.MAX_PAYLOAD_BYTES + b"}",
            congestion_control=zenoh.CongestionControl.BLOCK,
        )  # oversized: refused
        thread = threading.Thread(target=lambda: [states.put(s) for s in sent])
        thread.start()
        assert wait_for(lambda: followed.queued == 5)  # full: Zenoh's delivery waits for room
        handled: list[RobotState] = []

        def drain() -> bool:
            followed.handle(3, {keys.ROBOT_STATE: handled.append}, lambda: None)
            assert followed.queued <= 5
            return len(handled) >= len(sent)

        assert wait_for(drain, 30.0)
        thread.join()
        assert handled == sent  # every one, in order
        assert followed.dropped == 0 and bus.counters.get("follow_dropped") == 0
        assert bus.counters.get("oversized") == 1
    finally:
        followed.close()


def test_a_stuck_follow_worker_costs_counted_messages_not_memory(
    open_bus: Callable[[str], Bus], caplog: pytest.LogCaptureFixture
) -> None:
    from laif.services.fusion.follow import FollowedMessages

    cell = "followstuck"
    bus = open_bus(cell)
    followed = FollowedMessages(bus, cell, logging.getLogger("test.follow"), max_messages=3, block_s=0.2)
    try:
        publisher = open_bus(cell)
        assert subscribed(publisher.session, keys.ROBOT_STATE.key(cell))
        states = publisher.publisher(keys.ROBOT_STATE.key(cell))
        with caplog.at_level("WARNING", logger="test.follow"):
            for k in range(6):
                states.put(state_at(k * 0.002))
            assert wait_for(lambda: followed.dropped == 3, 20.0), followed.dropped
        assert followed.queued == 3 and bus.counters.get("follow_dropped") == 3
        assert any("no longer the recording's" in r.getMessage() for r in caplog.records)
    finally:
        followed.close()
