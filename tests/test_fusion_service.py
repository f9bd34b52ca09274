"""The fusion service: tick-grid fusion, pose interpolation, training, the model store over Zenoh."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, QueryFailed, ZenohSettings
from laif.common.covariance import CovarianceSettings, measurement_information
from laif.common.fusion import fit_residual_covariance, fuse_batch
from laif.common.geometry import look_at_rotation, matrix_to_quat_wxyz, so3_exp
from laif.common.messages import (
    CameraIntrinsics,
    CommandReply,
    FingertipObservation,
    ModelIndex,
    ModelRecord,
    RepetitionCommand,
    RepetitionEvent,
    RobotState,
)
from laif.common.model import first_prior, prior_from_record
from laif.common.pose_history import PoseHistory
from laif.common.covariance import project
from laif.common.service import run_service
from laif.common.settings import DmpSettings, ModelSettings
from laif.services.fusion.repetition import FusionSettingsCore, RepetitionFusion, train
from laif.services.fusion.service import FusionService, FusionSettings
from laif.simulation.scene import PIVOT_M, TablePath
from support.waiting import wait_for

INTRINSICS = CameraIntrinsics(fx_px=533.895, fy_px=534.07, cx_px=632.69, cy_px=379.6325, width_px=1280, height_px=720)
START_NS = 1_700_000_000_000_000_000
PIVOT = np.array(PIVOT_M)


def camera_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera circling slowly about the pivot, looking at it."""
    angle = 3.4 + 0.2 * t
    position = PIVOT + np.array([0.35 * np.cos(angle), 0.35 * np.sin(angle), 0.4])
    return position, look_at_rotation(position, PIVOT)


def state_at(t: float) -> RobotState:
    position, rotation = camera_pose(t)
    return RobotState(stamp_ns=START_NS + int(t * 1e9), frame_id="base", joint_positions_rad=(0.0,) * 6,
                      joint_velocities_rad_s=(0.0,) * 6, camera_position_m=tuple(position),
                      camera_quat_wxyz=tuple(matrix_to_quat_wxyz(rotation)), mode="running")


def observe(t: float, point: np.ndarray, camera: str = "camera", depth_offset: float = 0.0,
            start_ns: int = START_NS) -> FingertipObservation:
    """An exact observation of ``point`` from the camera pose at ``t`` (optionally a depth error)."""
    position, rotation = camera_pose(t)
    point_c = rotation.T @ (point - position)
    u, v = project(point_c, CovarianceSettings().intrinsics)
    depth = float(point_c[2] + depth_offset)
    return FingertipObservation(stamp_ns=start_ns + int(t * 1e9), frame_id=camera, camera=camera, seq=0,
                                hand_detected=True, hand_score=0.9, pixel_uv_px=(float(u), float(v)),
                                depth_m=depth, intrinsics=INTRINSICS)


def pose_lookup_from_states(states: list[RobotState]) -> Callable[[str, int], tuple[np.ndarray, np.ndarray] | None]:
    history = PoseHistory()
    for state in states:
        history.add(state.stamp_ns, np.array(state.camera_position_m), np.array(state.camera_quat_wxyz))
    return lambda _camera, stamp: history.at(stamp)


def test_pose_history_interpolates_position_and_rotation() -> None:
    history = PoseHistory(max_extrapolation_ns=1_000)
    r0 = np.eye(3)
    r1 = so3_exp(np.array([0.0, 0.0, 0.4]))
    history.add(0, np.zeros(3), matrix_to_quat_wxyz(r0))
    history.add(1_000_000, np.array([1.0, 2.0, 3.0]), matrix_to_quat_wxyz(r1))
    position, rotation = history.at(250_000)
    np.testing.assert_allclose(position, [0.25, 0.5, 0.75])
    np.testing.assert_allclose(rotation, so3_exp(np.array([0.0, 0.0, 0.1])), atol=1e-12)
    assert history.at(1_000_000 + 10_000) is None
    assert history.at(-10_000) is None
    history.add(500, np.ones(3), matrix_to_quat_wxyz(r0))  # out of order: ignored
    np.testing.assert_allclose(history.at(250_000)[0], [0.25, 0.5, 0.75])


def fusion_core() -> FusionSettingsCore:
    return FusionSettingsCore(tick_s=0.002, max_observation_age_s=0.1, camera_model=CovarianceSettings())


def test_observations_use_the_pose_at_capture_not_the_latest() -> None:
    states = [state_at(k * 0.002) for k in range(600)]
    truth = PIVOT + np.array([0.02, -0.03, 0.01])
    fusion = RepetitionFusion(START_NS, first_prior(ModelSettings()), fusion_core(),
                              pose_lookup_from_states(states), PIVOT)
    fusion.add(observe(0.5, truth))
    fusion.advance(START_NS + int(0.55 * 1e9))
    _, estimate, P, measured = fusion.result()
    observed = np.flatnonzero(measured)
    # From 0.5 s until the observation is 0.1 s old; measured exactly, with Q = 1e4 I the estimate is the point.
    assert observed[0] == 250 and observed[-1] == 275
    np.testing.assert_allclose(estimate[observed], np.broadcast_to(truth, (observed.size, 3)), atol=1e-5)
    assert not measured[:250].any()


def test_fusion_does_not_depend_on_arrival_order() -> None:
    states = [state_at(k * 0.002) for k in range(1000)]
    path = TablePath()
    observations = [observe(t, path.position(np.array([t]))[0], depth_offset=0.01 * np.sin(7 * t))
                    for t in np.arange(0.0, 1.9, 0.071)]

    def run(order: list[FingertipObservation], chunks: int) -> tuple[np.ndarray, np.ndarray]:
        fusion = RepetitionFusion(START_NS, first_prior(ModelSettings()), fusion_core(),
                                  pose_lookup_from_states(states), PIVOT)
        for observation in order:
            fusion.add(observation)
        for end in np.linspace(0.0, 1.95, chunks):
            fusion.advance(START_NS + int(end * 1e9))
        _, estimate, P, _ = fusion.result()
        return estimate, P

    estimate, P = run(observations, 4)
    shuffled = list(observations)
    np.random.default_rng(0).shuffle(shuffled)
    estimate_2, P_2 = run(shuffled, 17)
    np.testing.assert_array_equal(estimate, estimate_2)
    np.testing.assert_array_equal(P, P_2)


def test_two_cameras_are_fused_together() -> None:
    states = [state_at(k * 0.002) for k in range(200)]
    poses = pose_lookup_from_states(states)
    point = PIVOT + np.array([0.01, 0.02, 0.0])
    fusion = RepetitionFusion(START_NS, first_prior(ModelSettings()), fusion_core(), poses, PIVOT)
    fusion.add(observe(0.1, point, camera="left", depth_offset=0.05))
    fusion.add(observe(0.1, point, camera="right", depth_offset=-0.02))
    fusion.advance(START_NS + int(0.1 * 1e9))
    _, estimate, P, measured = fusion.result()
    assert measured[-1] == 2
    # The same tick fused by hand from the two measurements; before anything was seen the
    # first repetition predicts the fallback point (the pivot here).
    position, rotation = poses("left", START_NS + int(0.1 * 1e9))
    measurements = []
    for offset in (0.05, -0.02):
        point_c = rotation.T @ (point - position)
        pixel = project(point_c, CovarianceSettings().intrinsics)
        measurements.append(measurement_information(pixel, np.array(point_c[2] + offset), CovarianceSettings(),
                                                    camera_rotation=rotation, camera_position=position,
                                                    nominal_depth=np.array((rotation.T @ (PIVOT - position))[2])))
    x1 = PIVOT
    Q = np.eye(3) * 1e4
    expected, expected_P = fuse_batch(x1[None], Q[None], np.stack([m.point for m in measurements])[None],
                                      np.stack([m.information for m in measurements])[None])
    np.testing.assert_allclose(estimate[-1], expected[0], atol=1e-9)
    np.testing.assert_allclose(P[-1], expected_P[0], rtol=1e-9)


def test_training_keeps_w_p_and_residual_and_the_next_model_rebuilds_q() -> None:
    t = np.arange(2001) * 0.002
    estimate = TablePath(duration_s=4.0).position(t)
    P = np.broadcast_to(np.diag([1e-4, 2e-4, 3e-4]), (t.size, 3, 3)).copy()
    record = train("curve", 1, START_NS, t, estimate, P, np.ones(t.size, dtype=bool), DmpSettings().config())
    assert ModelRecord.decode(record.encode()) == record
    assert record.stats.ticks == 2001 and record.stats.measured_ticks == 2001
    np.testing.assert_allclose(record.stats.mean_det_P, 6e-12)
    settings = ModelSettings()
    prior = prior_from_record(record, settings)
    residual = np.array(record.fit_residual_m)
    np.testing.assert_allclose(prior.Q, P + fit_residual_covariance(residual, settings.residual_window_ticks))
    np.testing.assert_allclose(prior.x1, estimate + residual, atol=1e-12)
    paper = prior_from_record(record, ModelSettings(rule="paper"))
    np.testing.assert_array_equal(paper.Q, P)
    assert prior.duration_s == pytest.approx(4.0)


# --- the service through a real router -------------------------------------------------------


class ServiceThread:
    """A fusion service running in a thread of the test process."""

    def __init__(self, settings: FusionSettings) -> None:
        self.stop = threading.Event()
        self.codes: list[int] = []
        self.thread = threading.Thread(target=lambda: self.codes.append(run_service(FusionService, settings, self.stop)))
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)
        assert self.codes == [0]



def command(bus: Bus, action: str, skill: str = "curve") -> CommandReply:
    [reply] = bus.query(keys.REPETITION_COMMAND.key("fusiontest"), CommandReply,
                        RepetitionCommand(stamp_ns=time.time_ns(), action=action, skill=skill))
    return reply


@pytest.fixture()
def fusion_service(tmp_path: Path, client_settings: ZenohSettings):  # type: ignore[no-untyped-def]
    settings = FusionSettings(cell="fusiontest", skill="curve", store_dir=tmp_path / "models",
                              zenoh=client_settings, max_duration_s=5.0, hand_lost_timeout_s=0.0,
                              end_at_model_duration=False)
    service = ServiceThread(settings)
    yield settings
    service.close()


def run_live_repetition(bus: Bus, events: queue.Queue[RepetitionEvent], duration_s: float,
                        depth_offset: float = 0.0) -> int:
    """Start, stream states and observations in real time for ``duration_s``, stop; returns the repetition."""
    reply = command(bus, "start")
    assert reply.ok, reply.message
    started = events.get(timeout=5.0)
    assert started.event == "started"
    states, observations = bus.publisher(keys.ROBOT_STATE.key("fusiontest")), bus.publisher(
        keys.FINGERTIP.key("fusiontest", camera="camera"))
    path = TablePath(duration_s=duration_s)
    t0 = time.monotonic()
    next_observation = 0.0
    while (elapsed := time.monotonic() - t0) < duration_s:
        t = (started.stamp_ns - START_NS) / 1e9 + elapsed
        states.put(state_at(t))
        if elapsed >= next_observation:
            observations.put(observe(t, path.position(np.array([elapsed]))[0], depth_offset=depth_offset))
            next_observation += 0.05
        time.sleep(0.002)
    assert command(bus, "stop").ok
    assert events.get(timeout=5.0).event == "stopped"
    trained = events.get(timeout=10.0)
    assert trained.event == "trained" and trained.stats is not None
    return trained.repetition


def test_service_runs_repetitions_stores_models_and_serves_them(
    fusion_service: FusionSettings, open_bus: Callable[[str], Bus]
) -> None:
    bus = open_bus("fusiontest")
    events: queue.Queue[RepetitionEvent] = queue.Queue()
    bus.subscribe(keys.REPETITION_EVENT.key("fusiontest"), RepetitionEvent, events.put)
    assert wait_for(lambda: _answers(bus))

    assert not command(bus, "stop").ok  # nothing is running
    assert not command(bus, "start", skill="other").ok
    assert run_live_repetition(bus, events, 1.5, depth_offset=0.05) == 1
    assert run_live_repetition(bus, events, 1.5) == 2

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


def _answers(bus: Bus) -> bool:
    try:
        bus.query(keys.MODEL_INDEX.key("fusiontest"), ModelIndex, timeout_s=0.5)
    except QueryFailed:
        return False
    return True


def test_service_ends_a_repetition_at_its_maximum_duration(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    settings = FusionSettings(cell="fusiontest", skill="curve", store_dir=tmp_path / "models",
                              zenoh=client_settings, max_duration_s=0.3, hand_lost_timeout_s=0.0)
    service = ServiceThread(settings)
    try:
        bus = open_bus("fusiontest")
        events: queue.Queue[RepetitionEvent] = queue.Queue()
        bus.subscribe(keys.REPETITION_EVENT.key("fusiontest"), RepetitionEvent, events.put)
        assert wait_for(lambda: _answers(bus))
        assert command(bus, "start").ok
        assert events.get(timeout=5.0).event == "started"
        stopped = events.get(timeout=5.0)
        assert stopped.event == "stopped" and stopped.reason == "maximum duration reached"
        # Nothing was observed, yet the repetition is learned: the model is the prior's prediction.
        trained = events.get(timeout=5.0)
        assert trained.event == "trained" and trained.stats.measured_ticks == 0
    finally:
        service.close()
