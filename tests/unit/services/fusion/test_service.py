"""The fusion service's core without a bus: pose interpolation, fusion at the pose of capture and in any arrival
order, two cameras, training."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from laif.common.covariance import CovarianceSettings, measurement_information, project
from laif.common.dmp import DMP, DMPConfig
from laif.common.fusion import fit_residual_covariance, fuse_batch
from laif.common.geometry import matrix_to_quat_wxyz, so3_exp
from laif.common.messages import (
    FingertipObservation,
    ModelRecord,
    RobotState,
)
from laif.common.model import first_prior, prior_from_record
from laif.common.pose_history import PoseHistory
from laif.common.reference import PIVOT_M
from laif.common.repetition import RepetitionFusion, min_training_ticks, train
from laif.common.scene import TablePath, circling_camera_pose
from laif.common.settings import ModelSettings
from laif.services.fusion.settings import FusionSettings
from support.camera import ZED2, observation_of
from support.robot import circling_state

START_NS = 1_700_000_000_000_000_000
PIVOT = np.array(PIVOT_M)


def state_at(t: float) -> RobotState:
    """The robot state ``t`` seconds after START_NS into the circling camera motion."""
    return circling_state(START_NS + int(t * 1e9), t)


def observe(t: float, point: np.ndarray, camera: str = "camera", depth_offset: float = 0.0) -> FingertipObservation:
    """An exact observation of ``point`` from the circling camera's pose at ``t`` (optionally a depth error)."""
    return observation_of(
        point, *circling_camera_pose(t), START_NS + int(t * 1e9), camera=camera, depth_offset_m=depth_offset
    )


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


def fusion_settings() -> FusionSettings:
    return FusionSettings(max_observation_age_s=0.1)


def test_observations_use_the_pose_at_capture_not_the_latest() -> None:
    states = [state_at(k * 0.002) for k in range(600)]
    truth = PIVOT + np.array([0.02, -0.03, 0.01])
    fusion = RepetitionFusion(
        START_NS, first_prior(ModelSettings()), fusion_settings(), pose_lookup_from_states(states)
    )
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
    observations = [
        observe(t, path.position(np.array([t]))[0], depth_offset=0.01 * np.sin(7 * t))
        for t in np.arange(0.0, 1.9, 0.071)
    ]

    def run(order: list[FingertipObservation], chunks: int) -> tuple[np.ndarray, np.ndarray]:
        fusion = RepetitionFusion(
            START_NS, first_prior(ModelSettings()), fusion_settings(), pose_lookup_from_states(states)
        )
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
    fusion = RepetitionFusion(START_NS, first_prior(ModelSettings()), fusion_settings(), poses)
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
        pixel = project(point_c, ZED2)
        measurements.append(
            measurement_information(
                pixel,
                np.array(point_c[2] + offset),
                ZED2,
                CovarianceSettings(),
                camera_rotation=rotation,
                camera_position=position,
                nominal_depth=np.array((rotation.T @ (PIVOT - position))[2]),
            )
        )
    x1 = PIVOT
    Q = np.eye(3) * 1e4
    expected, expected_P = fuse_batch(
        x1[None],
        Q[None],
        np.stack([m.point for m in measurements])[None],
        np.stack([m.information for m in measurements])[None],
    )
    np.testing.assert_allclose(estimate[-1], expected[0], atol=1e-9)
    np.testing.assert_allclose(P[-1], expected_P[0], rtol=1e-9)


def test_training_keeps_w_p_and_residual_and_the_next_model_rebuilds_q() -> None:
    t = np.arange(2001) * 0.002
    estimate = TablePath(duration_s=4.0).position(t)
    P = np.broadcast_to(np.diag([1e-4, 2e-4, 3e-4]), (t.size, 3, 3)).copy()
    record = train("curve", 1, START_NS, t, estimate, P, np.ones(t.size, dtype=bool), DMPConfig())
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


# --- short repetitions and errors in the worker ------------------------------------------------


def test_training_refuses_repetitions_shorter_than_the_dmp_fit_needs() -> None:
    config = DMPConfig()
    minimum = min_training_ticks(config)
    assert minimum == config.savgol_window == 21

    def repetition(ticks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.arange(ticks) * 0.002
        estimate = np.column_stack([0.3 + 0.1 * t, 0.15 + 0.2 * t**2, 0.0 * t])
        return t, estimate, np.broadcast_to(np.eye(3) * 1e-4, (ticks, 3, 3)).copy()

    for ticks in (0, 1, 2, 5, 20):
        t, estimate, P = repetition(ticks)
        with pytest.raises(ValueError, match=f"{ticks} ticks is too short to train a DMP: at least 21"):
            train("curve", 1, START_NS, t, estimate, P, np.ones(ticks, dtype=bool), config)
    # The limit is DMP.fit's own: one tick fewer fails inside the fit, the minimum trains and loads back.
    t, estimate, P = repetition(minimum)
    with pytest.raises(ValueError, match="savgol_window"):
        DMP.fit(t[:-1], estimate[:-1], config)
    record = train("curve", 1, START_NS, t, estimate, P, np.ones(minimum, dtype=bool), config)
    assert record.stats.ticks == minimum
    prior_from_record(ModelRecord.decode(record.encode()), ModelSettings())
    gradient = DMPConfig(derivative="gradient")
    assert min_training_ticks(gradient) == 3
    DMP.fit(t[:3], estimate[:3], gradient)
