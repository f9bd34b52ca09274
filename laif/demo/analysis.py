"""Per-repetition figures of a live run, from the messages the pipeline published.

The fused estimate is compared with the simulated ground truth at the same
capture times; the occluded segment is the span of the stroke (the human's
true phase) in which the detector flagged the fingertip as occluded in
repetition 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from laif.common.geometry import FloatArray, quat_wxyz_to_matrix
from laif.common.messages import (
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    ModelRecord,
    RepetitionProgress,
    RobotState,
)
from laif.common.model import prior_from_record
from laif.common.progress import camera_rotation_rad
from laif.common.settings import ModelSettings
from laif.simulation.metrics import normalised_errors, skill_against_paths


@dataclass
class RepetitionLog:
    """What was published during one repetition (wall-clock stamps in ns)."""

    repetition: int
    start_ns: int
    stop_ns: int
    estimates: list[FusionEstimate] = field(default_factory=list)
    truth: list[GroundTruthPoint] = field(default_factory=list)
    observations: list[FingertipObservation] = field(default_factory=list)
    states: list[RobotState] = field(default_factory=list)
    record: ModelRecord | None = None
    progress: RepetitionProgress | None = None  # fusion's enough-repetitions cue

    def estimate_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Stamps (n,) ns, t_s (n,), positions (n, 3), covariances (n, 3, 3) of the published estimates."""
        estimates = sorted(self.estimates, key=lambda e: e.tick)
        return (
            np.array([e.stamp_ns for e in estimates], dtype=float),
            np.array([e.t_s for e in estimates]),
            np.array([e.position_m for e in estimates]),
            np.array([e.covariance_m2 for e in estimates]),
        )

    def truth_at(self, stamps_ns: FloatArray) -> FloatArray:
        """Ground truth interpolated at ``stamps_ns`` (n,) -> (n, 3)."""
        truth = sorted(self.truth, key=lambda g: g.stamp_ns)
        t = np.array([g.stamp_ns for g in truth], dtype=float)
        p = np.array([g.position_m for g in truth])
        return np.stack([np.interp(stamps_ns, t, p[:, axis]) for axis in range(3)], axis=-1)

    def reference_time_at(self, stamps_ns: FloatArray) -> FloatArray:
        """The human's true phase (reference time, s) interpolated at ``stamps_ns`` (n,) -> (n,)."""
        truth = sorted(self.truth, key=lambda g: g.stamp_ns)
        t = np.array([g.stamp_ns for g in truth], dtype=float)
        phase = np.array([g.t_s if g.reference_time_s is None else g.reference_time_s for g in truth])
        return np.interp(stamps_ns, t, phase)

    def truth_on_stroke(self, reference_s: FloatArray) -> FloatArray:
        """The true fingertip where the human's true phase was ``reference_s`` (n,) -> (n, 3) (the first time,
        when the human rested there)."""
        truth = sorted((g for g in self.truth if self.start_ns <= g.stamp_ns <= self.stop_ns), key=lambda g: g.stamp_ns)
        phase = np.maximum.accumulate([g.t_s if g.reference_time_s is None else g.reference_time_s for g in truth])
        phase, first = np.unique(phase, return_index=True)
        p = np.array([g.position_m for g in truth])[first]
        return np.stack([np.interp(reference_s, phase, p[:, axis]) for axis in range(3)], axis=-1)

    def demonstrated(self) -> FloatArray:
        """The true fingertip over the repetition, in time order (m, 3)."""
        truth = sorted((g for g in self.truth if self.start_ns <= g.stamp_ns <= self.stop_ns), key=lambda g: g.stamp_ns)
        return np.array([g.position_m for g in truth]).reshape(-1, 3)

    def camera_path(self) -> tuple[FloatArray, FloatArray]:
        """Camera positions (n, 3) and rotations (n, 3, 3) during the repetition."""
        states = [
            s for s in sorted(self.states, key=lambda s: s.stamp_ns) if self.start_ns <= s.stamp_ns <= self.stop_ns
        ]
        return (
            np.array([s.camera_position_m for s in states]).reshape(-1, 3),
            quat_wxyz_to_matrix(np.array([s.camera_quat_wxyz for s in states]).reshape(-1, 4)),
        )


def occluded_window(log: RepetitionLog) -> tuple[float, float] | None:
    """The span of the stroke (reference time, s) between the first and last occluded observation, or None.

    On the stroke, not on the clock: a person who repeats at another pace passes the occluded stretch at
    other times."""
    stamps = np.array([o.stamp_ns for o in log.observations if o.occluded], dtype=float)
    if not stamps.size:
        return None
    phase = log.reference_time_at(stamps)
    return float(phase.min()), float(phase.max())


def learned_estimate(record: ModelRecord) -> tuple[FloatArray, FloatArray, FloatArray]:
    """What a model was trained on, on its reference ticks: reference times (n,), the path (n, 3) and the
    repetition's fused P (n, 3, 3).

    The record keeps the DMP and its fit residual (rollout minus training data), so the training data is
    the rollout minus the residual: the skill's mean over the repetitions so far, with the person's spread
    estimated (the repetition's own fused estimate without it).
    """
    prior = prior_from_record(record, ModelSettings(tick_s=record.covariance_dt_s))
    assert prior.x1 is not None
    estimate = prior.x1 - np.array(record.fit_residual_m)
    return (np.arange(estimate.shape[0]) * record.covariance_dt_s, estimate, np.array(record.covariances_m2))


def repetition_row(
    experiment: str, log: RepetitionLog, window: tuple[float, float] | None, earlier: Sequence[RepetitionLog] = ()
) -> dict[str, object]:
    """One row of the demo table: the live estimates against the truth at their stamps (the headline: the
    hand at the same instant), and the learned skill (:func:`learned_estimate`) against the mean of the
    demonstrations so far (``earlier`` and this one): on the stroke (the simulated person's true phase, also
    over the occluded ``window``) and aligned by dynamic time warping (what a recording allows)."""
    assert log.record is not None
    errors: dict[str, float | None] = {
        "rms_error_m": None,
        "rms_error_occluded_m": None,
        "live_rms_error_m": None,
        "nees_mean": None,
        "skill_error_m": None,
    }
    if log.truth:  # a simulated camera's ground truth: a real cell has none
        reference_s, estimate, _ = learned_estimate(log.record)
        people = [*earlier, log]
        truth = np.mean([person.truth_on_stroke(reference_s) for person in people], axis=0)
        error = np.linalg.norm(estimate - truth, axis=1)
        if window is not None:
            segment = (reference_s >= window[0]) & (reference_s <= window[1])
            errors["rms_error_occluded_m"] = float(np.sqrt(np.mean(error[segment] ** 2))) if segment.any() else None
        stamps, t_s, live, P = log.estimate_arrays()
        inside = t_s <= (log.stop_ns - log.start_ns) / 1e9
        at = log.truth_at(stamps[inside])
        live_error = np.linalg.norm(live[inside] - at, axis=1)
        step = max(1, int(round(0.02 / log.record.covariance_dt_s)))
        errors.update(
            rms_error_m=float(np.sqrt(np.mean(error**2))),
            live_rms_error_m=float(np.sqrt(np.mean(live_error**2))),
            nees_mean=float(normalised_errors(live[inside], P[inside], at).mean()),
            skill_error_m=skill_against_paths(estimate[::step], [person.demonstrated() for person in people])[0],
        )
    stats = log.record.stats
    _, rotations = log.camera_path()
    return {
        "experiment": experiment,
        "rep": log.repetition,
        "mean_det_P": stats.mean_det_P,
        "max_det_P": stats.max_det_P,
        **errors,
        "skill_uncertainty_m": stats.skill_uncertainty_m,
        "person_spread_m": stats.person_spread_m,
        "camera_rotation_rad": camera_rotation_rad(rotations),
        "size_improvement": None if log.progress is None else log.progress.size_improvement,
        "enough": None if log.progress is None else log.progress.enough,
    }


def theorem1_fraction(previous: ModelRecord, current: ModelRecord) -> float:
    """Fraction of the common phases at which the skill's uncertainty shrank from ``previous`` to ``current``:
    det M where the records carry the skill's covariance (the person's spread estimated), else det P (the
    paper's Theorem 1)."""

    def covariances(record: ModelRecord) -> FloatArray:
        return np.array(record.skill_covariances_m2 if record.has_spread else record.covariances_m2)

    before, after = covariances(previous), covariances(current)
    n = min(len(before), len(after))
    return float(np.mean(np.linalg.det(after[:n]) < np.linalg.det(before[:n])))
