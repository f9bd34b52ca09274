"""Per-repetition figures every simulation and the demo report."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RepetitionReport:
    """One row of the per-repetition table (SI units; det P in m^(2D))."""

    rep: int
    mean_det_P: float
    max_det_P: float
    rms_error_m: float
    nees_mean: float
    sensor_rotation_rad: float

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


def normalised_errors(estimate: FloatArray, covariance: FloatArray, truth: FloatArray) -> FloatArray:
    """``e^T P^-1 e`` per tick: estimate (N, D), covariance (N, D, D), truth (N, D) -> (N,)."""
    error = estimate - truth
    lower = np.linalg.cholesky(covariance)
    whitened = np.linalg.solve(lower, error[..., None])[..., 0]
    return np.einsum("nd,nd->n", whitened, whitened)


def repetition_report(
    rep: int, estimate: FloatArray, covariance: FloatArray, truth: FloatArray, sensor_rotation_rad: float
) -> RepetitionReport:
    """Figures of one repetition from its fused estimate (N, D), covariance (N, D, D) and ground truth (N, D)."""
    det = np.linalg.det(covariance)
    error = estimate - truth
    return RepetitionReport(
        rep=rep,
        mean_det_P=float(det.mean()),
        max_det_P=float(det.max()),
        rms_error_m=float(np.sqrt(np.mean(np.einsum("nd,nd->n", error, error)))),
        nees_mean=float(normalised_errors(estimate, covariance, truth).mean()),
        sensor_rotation_rad=float(sensor_rotation_rad),
    )


def format_table(rows: list[dict[str, object]], columns: list[str]) -> str:
    """A plain-text table of ``rows`` (dicts) with the given column order."""

    def cell(value: object) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    body = [[cell(row.get(c)) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in body)) if body else len(c) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(r, widths)) for r in body]
    return "\n".join(lines)
