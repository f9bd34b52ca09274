"""The paper's experiment in one process: a fingertip on a table, an eye-in-hand RGB-D camera flying freely.

The camera has the ZED 2 intrinsics and the paper's noise model; observations
arrive at the paper's detector rate (about 14 Hz) while fusion and control run
on the 2 ms tick grid, each tick using the newest observation that is not too
old, transformed with the camera pose at its capture. The camera turns about
the pivot with the active-perception law and keeps above the minimum height.
The same core functions serve the services; only the robot is replaced by an
ideal twist integrator.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from laif.common.covariance import CovarianceSettings, measurement_information
from laif.common.dmp import DMP, DMPConfig
from laif.common.fusion import first_repetition_covariance, fuse_batch, model_covariance
from laif.common.geometry import so3_exp, so3_log
from laif.common.viewpoint import ViewpointSettings, viewpoint_step
from laif.services.robot_bridge.safety import workspace_limit_twist
from laif.simulation.metrics import FloatArray, RepetitionReport, repetition_report
from laif.simulation.paper2d import ModelRule
from laif.common.scene import (
    DEFAULT_STARTS,
    PIVOT_M,
    CameraNoise,
    CameraStart,
    Sphere,
    TablePath,
    place_occluder,
    view_fingertip,
)

Experiment = Literal["no_occlusion", "occlusion"]
EXPERIMENTS: tuple[Experiment, ...] = ("no_occlusion", "occlusion")


@dataclass(frozen=True)
class Paper3DSettings:
    """Every parameter of the 3-D experiment (SI units).

    ``camera_model`` is what fusion and control assume (the paper's 40 px,
    0.3 m); ``camera_noise`` is what the simulated camera really does.
    """

    dt_s: float = 2e-3
    path: TablePath = field(default_factory=TablePath)
    observation_period_s: float = 0.072
    max_observation_age_s: float = 0.1
    camera_model: CovarianceSettings = field(default_factory=CovarianceSettings)
    camera_noise: CameraNoise = field(default_factory=CameraNoise)
    control: ViewpointSettings = field(
        default_factory=lambda: ViewpointSettings(gain=0.5, objective="logdet", gradient="exact")
    )
    model_rule: ModelRule = "consistent"
    residual_window_ticks: int = 125
    sigma0_m: float = 100.0
    dmp: DMPConfig = field(default_factory=DMPConfig)
    starts: tuple[CameraStart, ...] = DEFAULT_STARTS
    min_camera_height_m: float = 0.20
    workspace_lower_m: tuple[float, float, float] = (-1.0, -1.0, 0.0)
    workspace_upper_m: tuple[float, float, float] = (1.0, 1.0, 1.2)
    occluder_radius_m: float = 0.035
    occluder_offset_m: float = 0.12

    @classmethod
    def paper(cls, **overrides: object) -> Paper3DSettings:
        """The reference's options: eq. (11) gradient of det P with ka = 5e4, ``iQ = (i-1)P``."""
        paper = cls(control=ViewpointSettings(gain=1e5, objective="det", gradient="paper"), model_rule="paper")
        return replace(paper, **overrides)  # type: ignore[arg-type]

    def start(self, rep: int) -> CameraStart:
        return self.starts[(rep - 1) % len(self.starts)]


@dataclass
class Paper3DRepetition:
    """What one repetition produced (for the table, the figures and the tests)."""

    report: RepetitionReport
    rms_error_occluded_m: float | None
    t_s: FloatArray
    truth_m: FloatArray
    prediction_m: FloatArray
    estimate_m: FloatArray
    P: FloatArray
    Q: FloatArray
    camera_position_m: FloatArray
    observations_m: FloatArray
    observation_occluded: FloatArray
    hidden: FloatArray


def run_repetition(
    settings: Paper3DSettings, rep: int, model: DMP, Q: FloatArray, occluder: Sphere | None,
    active: bool, rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray, FloatArray, dict[str, FloatArray], float]:
    """Control loop of one repetition; returns (estimate, P, x1, logs, camera rotation)."""
    pivot = np.asarray(PIVOT_M)
    n = Q.shape[0]
    t = np.arange(n) * settings.dt_s
    truth = settings.path.position(t)
    x1 = model.rollout(t)
    position, rotation = settings.start(1 if not active else rep).pose(pivot)
    start_rotation = rotation
    every = max(1, int(round(settings.observation_period_s / settings.dt_s)))
    max_age_ticks = int(settings.max_observation_age_s / settings.dt_s)
    obs_points = np.full((n, 3), np.nan)
    obs_info = np.zeros((n, 3, 3))
    obs_valid = np.zeros(n, dtype=bool)
    obs_occluded = np.zeros(n, dtype=bool)
    hidden = np.zeros(n, dtype=bool)
    camera_positions = np.empty((n, 3))
    rotation_total = 0.0
    box_lower, box_upper = np.array(settings.workspace_lower_m), np.array(settings.workspace_upper_m)
    latest: tuple[int, FloatArray, bool] | None = None  # (tick, world point, occluded)
    for k in range(n):
        camera_positions[k] = position
        if k % every == 0:
            view = view_fingertip(truth[k], position, rotation, settings.camera_model.intrinsics,
                                  settings.camera_noise, rng, occluder)
            hidden[k] = view.hidden
            if view.pixel is not None:
                nominal = float((rotation.T @ (x1[k] - position))[2])
                measurement = measurement_information(
                    view.pixel, np.array(view.depth_m), settings.camera_model, view.occluded,
                    camera_rotation=rotation, camera_position=position,
                    nominal_depth=np.array(max(nominal, settings.camera_model.depth_min_m)),
                )
                latest = (k, measurement.point, view.occluded)
                obs_points[k], obs_info[k], obs_valid[k], obs_occluded[k] = (
                    measurement.point, measurement.information, True, view.occluded)
        if latest is not None and k - latest[0] > max_age_ticks:
            latest = None
        if latest is not None and k % every != 0:
            obs_points[k], obs_info[k], obs_valid[k] = obs_points[latest[0]], obs_info[latest[0]], True
        if not active:
            continue
        target = latest[1] if latest is not None else x1[k]
        if (rotation.T @ (target - position))[2] <= 0.0:
            continue
        step = viewpoint_step(Q[k], rotation, position, pivot, settings.camera_model, target,
                              bool(latest[2]) if latest is not None else False, settings.control)
        twist = workspace_limit_twist(position, np.concatenate([step.v, step.omega]), settings.min_camera_height_m,
                                      box_lower, box_upper, settings.dt_s).value
        position = position + twist[:3] * settings.dt_s
        rotation = so3_exp(twist[3:] * settings.dt_s) @ rotation
        rotation_total += float(np.linalg.norm(twist[3:])) * settings.dt_s
    estimate, P = fuse_batch(x1, Q, obs_points[:, None, :], obs_info[:, None, :, :], obs_valid[:, None])
    logs = {"truth": truth, "camera": camera_positions, "observations": np.where(obs_valid[:, None], obs_points, np.nan),
            "observation_occluded": obs_occluded, "hidden": hidden,
            "net_rotation": np.array(np.linalg.norm(so3_log(rotation @ start_rotation.T)))}
    return estimate, P, x1, logs, rotation_total


def simulate_paper3d(
    repetitions: int, experiment: Experiment, settings: Paper3DSettings | None = None, active: bool = True,
    seed: int = 0,
) -> list[Paper3DRepetition]:
    """Run one experiment for ``repetitions`` repetitions; deterministic for a seed."""
    settings = settings or Paper3DSettings()
    rng = np.random.default_rng(seed)
    n = int(round(settings.path.duration_s / settings.dt_s)) + 1
    t = np.arange(n) * settings.dt_s
    truth = settings.path.position(t)
    occluder = (place_occluder(settings.path, settings.start(1), settings.occluder_radius_m, settings.occluder_offset_m)
                if experiment == "occlusion" else None)
    model = DMP.linear(truth[0], truth[-1], settings.path.duration_s, settings.dmp)
    Q = first_repetition_covariance(n, dim=3, sigma0=settings.sigma0_m)
    occluded_segment: np.ndarray | None = None
    results: list[Paper3DRepetition] = []
    for rep in range(1, repetitions + 1):
        estimate, P, x1, logs, rotation_total = run_repetition(settings, rep, model, Q, occluder, active, rng)
        if occluder is not None and occluded_segment is None:
            occluded_segment = occluded_ticks(logs["hidden"], settings)
        report = repetition_report(rep, estimate, P, logs["truth"], rotation_total)
        occluded_rms = None
        if occluded_segment is not None and occluded_segment.any():
            error = estimate[occluded_segment] - logs["truth"][occluded_segment]
            occluded_rms = float(np.sqrt(np.mean(np.sum(error**2, axis=1))))
        results.append(Paper3DRepetition(report, occluded_rms, t, logs["truth"], x1, estimate, P, Q,
                                         logs["camera"], logs["observations"], logs["observation_occluded"],
                                         logs["hidden"]))
        model = DMP.fit(t, estimate, settings.dmp)
        Q = model_covariance(P, settings.model_rule, model.residual(t, estimate), settings.residual_window_ticks)
    return results


def occluded_ticks(hidden_frames: FloatArray, settings: Paper3DSettings) -> np.ndarray:
    """Ticks between the first and last frame of repetition 1 in which the occluder hid the fingertip."""
    frames = np.flatnonzero(hidden_frames)
    segment = np.zeros(hidden_frames.shape[0], dtype=bool)
    if frames.size:
        segment[frames[0]: frames[-1] + 1] = True
    return segment
