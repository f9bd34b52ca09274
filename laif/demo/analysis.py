"""Per-repetition figures of a live run, from the messages the pipeline published.

The fused estimate is compared with the simulated ground truth at the same
capture times; the occluded segment is the span of repetition 1 in which the
detector flagged the fingertip as occluded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from laif.common.geometry import FloatArray, quat_wxyz_to_matrix, so3_log
from laif.common.messages import FingertipObservation, FusionEstimate, GroundTruthPoint, ModelRecord, RobotState
from laif.simulation.metrics import normalised_errors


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

    def estimate_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Stamps (n,) ns, t_s (n,), positions (n, 3), covariances (n, 3, 3) of the published estimates."""
        estimates = sorted(self.estimates, key=lambda e: e.tick)
        return (np.array([e.stamp_ns for e in estimates], dtype=float), np.array([e.t_s for e in estimates]),
                np.array([e.position_m for e in estimates]), np.array([e.covariance_m2 for e in estimates]))

    def truth_at(self, stamps_ns: FloatArray) -> FloatArray:
        """Ground truth interpolated at ``stamps_ns`` (n,) -> (n, 3)."""
        truth = sorted(self.truth, key=lambda g: g.stamp_ns)
        t = np.array([g.stamp_ns for g in truth], dtype=float)
        p = np.array([g.position_m for g in truth])
        return np.stack([np.interp(stamps_ns, t, p[:, axis]) for axis in range(3)], axis=-1)

    def camera_path(self) -> tuple[FloatArray, FloatArray]:
        """Camera positions (n, 3) and rotations (n, 3, 3) during the repetition."""
        states = [s for s in sorted(self.states, key=lambda s: s.stamp_ns) if self.start_ns <= s.stamp_ns <= self.stop_ns]
        return (np.array([s.camera_position_m for s in states]).reshape(-1, 3),
                quat_wxyz_to_matrix(np.array([s.camera_quat_wxyz for s in states]).reshape(-1, 4)))


def occluded_window(log: RepetitionLog) -> tuple[float, float] | None:
    """Repetition time span (s) between the first and last occluded observation, or None."""
    times = [(o.stamp_ns - log.start_ns) / 1e9 for o in log.observations if o.occluded]
    return (min(times), max(times)) if times else None


def camera_rotation_rad(rotations: FloatArray) -> float:
    """Total rotation angle along a sequence of camera orientations (n, 3, 3)."""
    if rotations.shape[0] < 2:
        return 0.0
    relative = rotations[1:] @ np.swapaxes(rotations[:-1], -1, -2)
    return float(sum(np.linalg.norm(so3_log(r)) for r in relative))


def repetition_row(experiment: str, log: RepetitionLog, window: tuple[float, float] | None) -> dict[str, object]:
    """One row of the demo table."""
    stamps, t_s, estimate, P = log.estimate_arrays()
    inside = (t_s <= (log.stop_ns - log.start_ns) / 1e9)
    stamps, t_s, estimate, P = stamps[inside], t_s[inside], estimate[inside], P[inside]
    truth = log.truth_at(stamps)
    error = np.linalg.norm(estimate - truth, axis=1)
    occluded_rms = None
    if window is not None:
        segment = (t_s >= window[0]) & (t_s <= window[1])
        occluded_rms = float(np.sqrt(np.mean(error[segment] ** 2))) if segment.any() else None
    stats = log.record.stats if log.record is not None else None
    _, rotations = log.camera_path()
    return {
        "experiment": experiment,
        "rep": log.repetition,
        "mean_det_P": None if stats is None else stats.mean_det_P,
        "max_det_P": None if stats is None else stats.max_det_P,
        "rms_error_m": float(np.sqrt(np.mean(error**2))),
        "rms_error_occluded_m": occluded_rms,
        "nees_mean": float(normalised_errors(estimate, P, truth).mean()),
        "camera_rotation_rad": camera_rotation_rad(rotations),
    }


def theorem1_fraction(previous: ModelRecord, current: ModelRecord) -> float:
    """Fraction of the common ticks at which det P of ``current`` is below that of ``previous``."""
    n = min(len(previous.covariances_m2), len(current.covariances_m2))
    det_previous = np.linalg.det(np.array(previous.covariances_m2[:n]))
    det_current = np.linalg.det(np.array(current.covariances_m2[:n]))
    return float(np.mean(det_current < det_previous))
