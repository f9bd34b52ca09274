"""Trained model records of a synthetic skill, as the model store's tests save and load them."""

from __future__ import annotations

import numpy as np

from laif.common.dmp import DMP
from laif.common.messages import ModelRecord, RepetitionStats

DT = 0.002


def make_record(skill: str = "table_curve", repetition: int = 1, ticks: int = 200, seed: int = 0) -> ModelRecord:
    """A realistic record: a DMP fitted on a curve, random SPD P(t), the fit residual."""
    rng = np.random.default_rng(seed)
    t = np.arange(max(ticks, 30)) * DT  # the DMP's derivative filter needs some samples
    curve = np.stack([0.3 + 0.1 * np.sin(3 * t), 0.15 + 0.05 * np.cos(2 * t), 0.02 * t], axis=1)
    curve += rng.normal(scale=1e-3, size=curve.shape)
    dmp = DMP.fit(t, curve)
    residual = dmp.residual(t, curve)[:ticks]
    t = t[:ticks]
    factors = rng.normal(scale=1e-2, size=(ticks, 3, 3))
    covariances = factors @ factors.transpose(0, 2, 1) + 1e-6 * np.eye(3)
    covariances = 0.5 * (covariances + covariances.transpose(0, 2, 1))
    dets = np.linalg.det(covariances)
    stats = RepetitionStats(
        ticks=ticks,
        measured_ticks=ticks - 3,
        duration_s=float(t[-1]),
        mean_det_P=float(dets.mean()),
        max_det_P=float(dets.max()),
    )
    return ModelRecord(
        stamp_ns=1_700_000_000_000_000_000 + repetition,
        frame_id="base",
        skill=skill,
        repetition=repetition,
        dmp=dmp.to_record(),
        covariance_dt_s=DT,
        covariances_m2=covariances.tolist(),
        fit_residual_m=residual.tolist(),
        stats=stats,
    )


def bits(values: object) -> bytes:
    return np.asarray(values, dtype=np.float64).tobytes()


def assert_bit_exact(loaded: ModelRecord, saved: ModelRecord) -> None:
    assert loaded == saved
    assert bits(loaded.covariances_m2) == bits(saved.covariances_m2)
    assert bits(loaded.fit_residual_m) == bits(saved.fit_residual_m)
    assert bits(loaded.dmp["weights"]) == bits(saved.dmp["weights"])
    assert loaded.encode() == saved.encode()
