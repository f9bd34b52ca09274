"""The reference planar simulation (the paper's MATLAB study), repetition by repetition.

A point moves along a known planar curve; a sensor with an elongated
covariance (large along its heading, small across) turns about the scene
centre to shrink det P. Each repetition fuses the DMP prediction of the
previous estimate with the measurements, then retrains the DMP on the new
estimate. With :meth:`Paper2DSettings.paper` the paper's options (eq. 11
gradient, ``Q = previous P``) reproduce the reference; the defaults use the
exact gradient and the consistent model covariance (``Q = P + Q_fit``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from laif.common.covariance import information_from_covariance
from laif.common.dmp import DMP, DMPConfig, smoothstep5
from laif.common.fusion import first_repetition_covariance, fuse_batch, model_covariance
from laif.common.geometry import rotation_2d
from laif.common.settings import ModelSettings
from laif.common.viewpoint import ViewpointSettings, viewpoint_step
from laif.simulation.metrics import FloatArray, RepetitionReport, repetition_report


@dataclass(frozen=True)
class Paper2DSettings:
    """Every parameter of the planar study (SI units).

    ``noise_start_s``/``noise_end_s`` bound the burst of measurement noise:
    at 1-based steps ``k`` with ``k % noise_hold_steps == noise_phase`` a new
    sensor-frame draw is taken and held; outside the burst measurements are exact.
    """

    model: ModelSettings = field(
        default_factory=lambda: ModelSettings(tick_s=1e-3, sigma0_m=10.0, residual_window_ticks=250)
    )
    duration_s: float = 10.0
    sensor_sigma_m: tuple[float, float] = (0.8, 0.03)
    # The planar sensor turns freely: no twist saturation.
    control: ViewpointSettings = ViewpointSettings(gain=0.2, max_angular_rad_s=math.inf, max_linear_m_s=math.inf)
    dmp: DMPConfig = field(default_factory=lambda: DMPConfig(n_kernels=40, alpha=4.0, beta=1.0))
    noise: bool = True
    noise_start_s: float = 3.0
    noise_end_s: float = 3.5
    noise_hold_steps: int = 40
    noise_phase: int = 30
    sensor_start_m: tuple[float, float] = (3.0, 0.0)
    sensor_start_step_m: float = 0.1

    @classmethod
    def paper(cls, **overrides: object) -> Paper2DSettings:
        """The reference's options: eq. (11) gradient of det P with its gain, and ``iQ = (i-1)P``.

        The gain belongs to the gradient form: eq. (11) is larger than the
        true derivative by about the eccentricity of Sigma (x355 here), so
        the exact gradient gets the scale-free log det objective and its own gain.
        """
        paper = cls(
            control=cls().control.model_copy(update={"gradient": "paper", "objective": "det", "gain": 400.0}),
            model=cls().model.model_copy(update={"rule": "paper"}),
        )
        return replace(paper, **overrides)  # type: ignore[arg-type]


def smooth_transition(t: FloatArray, start: float, end: float, duration: float) -> FloatArray:
    """Fifth-order polynomial from ``start`` to ``end`` over ``[0, duration]``, held afterwards."""
    return start + (end - start) * smoothstep5(np.asarray(t, dtype=float) / duration)


def ground_truth(t: FloatArray) -> FloatArray:
    """The reference curve ``pd(t)``, (N,) -> (N, 2) metres."""
    s = smooth_transition(t, 0.5, -0.3, 9.0)
    return np.stack([0.5 * np.cos(0.2 * np.pi * t) + s + 0.2, -1.3 * s - 0.2], axis=-1)


def noise_burst(settings: Paper2DSettings, n_ticks: int, rng: np.random.Generator) -> FloatArray:
    """Sensor-frame measurement noise of one repetition, (n_ticks, 2); zero outside the burst."""
    t = np.arange(n_ticks) * settings.model.tick_s
    step = np.arange(1, n_ticks + 1)
    inside = (t > settings.noise_start_s) & (t < settings.noise_end_s) & settings.noise
    draws = inside & (step % settings.noise_hold_steps == settings.noise_phase)
    fresh = rng.standard_normal((int(draws.sum()), 2)) * np.asarray(settings.sensor_sigma_m)
    # Each draw is held until the next one; before the first draw the noise is zero.
    index = np.cumsum(draws) - 1
    held = np.where(index[:, None] >= 0, np.vstack([fresh, np.zeros((1, 2))])[index], 0.0)
    return np.where(inside[:, None], held, 0.0)


@dataclass(frozen=True)
class SensorPath:
    """Sensor trajectory of one repetition: positions (N, 2), headings (N,), heading rates (N,)."""

    position_m: FloatArray
    heading_rad: FloatArray
    heading_rate_rad_s: FloatArray


def sensor_covariance(heading: FloatArray, sigma_m: tuple[float, float]) -> FloatArray:
    """World-frame covariance of a sensor with heading ``theta``, (N,) -> (N, 2, 2)."""
    rotation = rotation_2d(heading)
    return rotation @ np.diag(np.square(sigma_m)) @ np.swapaxes(rotation, -1, -2)


def drive_sensor(
    Q: FloatArray, start: FloatArray, pivot: FloatArray, settings: Paper2DSettings, active: bool
) -> SensorPath:
    """Euler-integrate the control law (heading rate and motion about the pivot) over one repetition.

    Parameters
    ----------
    Q : (N, 2, 2) model covariance of each tick.
    start : (2,) sensor position at the first tick; it heads at ``pivot`` (2,).
    """
    n = Q.shape[0]
    sigma_c = np.diag(np.square(settings.sensor_sigma_m))
    position = np.array(start, dtype=float)
    heading = float(np.arctan2(*(pivot - position)[::-1]))
    positions, headings, rates = np.empty((n, 2)), np.empty(n), np.zeros(n)
    for k in range(n):
        positions[k], headings[k] = position, heading
        if active:
            step = viewpoint_step(Q[k], rotation_2d(heading), position, pivot, sigma_c, settings=settings.control)
            rates[k] = float(step.omega)
            heading += rates[k] * settings.model.tick_s
            position = position + step.v * settings.model.tick_s
    return SensorPath(positions, headings, rates)


@dataclass
class Paper2DRepetition:
    """What one repetition produced (kept for figures and tests)."""

    report: RepetitionReport
    t_s: FloatArray
    truth_m: FloatArray
    measurement_m: FloatArray
    prediction_m: FloatArray
    estimate_m: FloatArray
    P: FloatArray
    Q: FloatArray
    sensor: SensorPath


def simulate_paper2d(
    repetitions: int, settings: Paper2DSettings | None = None, active: bool = True, seed: int = 0
) -> list[Paper2DRepetition]:
    """Run ``repetitions`` repetitions; deterministic for a seed."""
    settings = settings or Paper2DSettings()
    rng = np.random.default_rng(seed)
    n_ticks = int(round(settings.duration_s / settings.model.tick_s)) + 1
    t = np.arange(n_ticks) * settings.model.tick_s
    truth = ground_truth(t)
    pivot = truth.mean(axis=0)
    model = DMP.linear(truth[0], truth[-1], settings.duration_s, settings.dmp)
    Q = first_repetition_covariance(n_ticks, dim=2, sigma0=settings.model.sigma0_m)
    results: list[Paper2DRepetition] = []
    for rep in range(1, repetitions + 1):
        x1 = model.rollout(t)
        start = np.array(settings.sensor_start_m)
        if active:
            start = start + np.array([0.0, settings.sensor_start_step_m * (rep - 1)])
        sensor = drive_sensor(Q, start, pivot, settings, active)
        sigma = sensor_covariance(sensor.heading_rad, settings.sensor_sigma_m)
        rotation = rotation_2d(sensor.heading_rad)
        measured = truth + np.einsum("nij,nj->ni", rotation, noise_burst(settings, n_ticks, rng))
        information = information_from_covariance(sigma)
        estimate, P = fuse_batch(x1, Q, measured[:, None, :], information[:, None, :, :])
        rotation_total = float(np.sum(np.abs(sensor.heading_rate_rad_s)) * settings.model.tick_s)
        report = repetition_report(rep, estimate, P, truth, rotation_total)
        results.append(Paper2DRepetition(report, t, truth, measured, x1, estimate, P, Q, sensor))
        model = DMP.fit(t, estimate, settings.dmp)
        Q = model_covariance(P, settings.model.rule, model.residual(t, estimate), settings.model.residual_window_ticks)
    return results
