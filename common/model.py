"""The model of a repetition: the DMP prediction x1(t) and the model covariance Q(t) on the tick grid.

Built from the stored previous repetition (its DMP record, its covariances and
fit residual, and the model settings it carries); fusion fuses against it and
the viewpoint service steers with the same Q(t).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from laif.common.alignment import interpolate_ticks
from laif.common.dmp import DMP
from laif.common.fusion import first_repetition_covariance, model_covariance
from laif.common.geometry import FloatArray
from laif.common.messages import ModelRecord
from laif.common.settings import ModelSettings


@dataclass(frozen=True)
class Prior:
    """Prediction ``x1`` (N, 3) and covariance ``Q`` (N, 3, 3) of one repetition, on ticks of ``tick_s``.

    ``x1`` is None for the first repetition (no model yet); ``duration_s`` is
    the model's duration on its reference ticks, ``(N - 1) tick`` (None for
    the first). Ticks past the end use the last value.
    """

    x1: FloatArray | None
    Q: FloatArray
    duration_s: float | None
    tick_s: float = 0.002

    def covariance(self, ticks: np.ndarray) -> FloatArray:
        """Q at tick indices (n,) -> (n, 3, 3)."""
        return self.Q[np.minimum(ticks, self.Q.shape[0] - 1)]

    def prediction(self, tick: int) -> FloatArray | None:
        return None if self.x1 is None else self.x1[min(tick, self.x1.shape[0] - 1)]


def first_prior(settings: ModelSettings) -> Prior:
    """The first repetition: no prediction, ``Q = sigma0^2 I``."""
    return Prior(None, first_repetition_covariance(1, 3, settings.sigma0_m), None, settings.tick_s)


def prior_for(latest: ModelRecord | None, settings: ModelSettings) -> Prior:
    """The model of the next repetition: from the newest stored one, or the first repetition's without one."""
    return first_prior(settings) if latest is None else prior_from_record(latest, settings)


def resampled(values: FloatArray, step_s: float, count: int, new_step_s: float) -> FloatArray:
    """``values`` (N, ...) ``step_s`` apart from 0, linearly interpolated at ``count`` points ``new_step_s`` apart
    from 0 (held beyond the last) -> (count, ...)."""
    return interpolate_ticks(values, np.arange(count) * (new_step_s / step_s))


def prior_from_record(record: ModelRecord, settings: ModelSettings) -> Prior:
    """The next repetition's model: the DMP rolled out on the tick grid, and ``Q``.

    ``Q`` is built as the record's own model settings say (``settings`` for a record from before version 3):
    the skill's uncertainty plus the person's spread, ``M + S``, where the record carries the spread, else the
    previous ``P``; plus ``Q_fit`` with the consistent rule (:class:`~laif.common.settings.ModelSettings`).
    """
    if not math.isclose(record.covariance_dt_s, settings.tick_s):
        raise ValueError(
            f"model {record.skill}/{record.repetition} was fused at {record.covariance_dt_s} s ticks, "
            f"this service ticks at {settings.tick_s} s (setting model.tick_s)"
        )
    model = record.model or settings
    P = np.asarray(record.covariances_m2, dtype=float)
    residual = np.asarray(record.fit_residual_m, dtype=float) if record.fit_residual_m else None
    if model.rule == "consistent" and residual is None:
        raise ValueError(f"model {record.skill}/{record.repetition} has no fit residual for the consistent rule")
    n = P.shape[0]
    base = P
    if record.has_spread:
        assert record.spread_dt_s is not None  # the record's validator requires it with the spread
        spread = np.asarray(record.skill_covariances_m2, dtype=float) + np.asarray(record.person_spread_m2, dtype=float)
        base = resampled(spread, record.spread_dt_s, n, settings.tick_s)
    dmp = DMP.from_record(record.dmp)
    t = np.arange(n) * settings.tick_s
    if record.phase_map_s:
        # Trained on the reference ticks with the repetition's own duration as its time scale: the rollout
        # over that duration, sampled on the reference ticks.
        t = t * (dmp.duration / ((n - 1) * settings.tick_s))
    Q = model_covariance(base, model.rule, residual, model.residual_window_ticks)
    return Prior(dmp.rollout(t), Q, (n - 1) * settings.tick_s, settings.tick_s)
