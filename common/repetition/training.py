"""Training at the end of a repetition: what the DMP learns, and the model record it is kept as.

With the person's spread estimated (``model.person_spread = "estimated"``,
:mod:`laif.common.spread`) the DMP learns the skill's mean over every
repetition so far, and the record keeps, on a phase grid, the spread ``S``,
the skill's covariance ``M`` and this repetition's data-only information (what
the next repetitions estimate the spread from); without it, the DMP learns
this repetition's fused estimate, as the paper does. Either way the record
keeps the repetition's own ``P(t)`` on the reference ticks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from laif.common.alignment import interpolate_ticks, reaching_ticks
from laif.common.dmp import DMP, DMPConfig
from laif.common.geometry import FloatArray
from laif.common.messages import ModelRecord, RepetitionStats
from laif.common.settings import ModelSettings
from laif.common.spread import PhaseObservations, estimate_spread, spread_rms_m, typical_size_m


@dataclass(frozen=True)
class SpreadSummary:
    """What a record keeps of the spread (G points of a phase grid ``grid_s`` apart, from 0 to the end).

    Attributes
    ----------
    spread_m2 : (G, 3, 3) the person's spread ``S``; ``dof`` (G,) its evidence.
    skill_covariance_m2 : (G, 3, 3) the skill's covariance ``M``.
    information_m2, information_vector : (G, 3, 3), (G, 3) this repetition's data-only information.
    observations : this repetition's own observations with a depth, each once, on the reference time.
    """

    grid_s: float
    spread_m2: FloatArray
    dof: FloatArray
    skill_covariance_m2: FloatArray
    information_m2: FloatArray
    information_vector: FloatArray
    observations: PhaseObservations

    @classmethod
    def of_record(cls, record: ModelRecord) -> SpreadSummary | None:
        if not record.has_spread:
            return None
        assert record.spread_dt_s is not None
        observations = PhaseObservations(
            np.asarray(record.observed_phase_s, dtype=float),
            np.asarray(record.observed_points_m, dtype=float).reshape(-1, 3),
            np.asarray(record.observed_covariances_m2, dtype=float).reshape(-1, 3, 3),
        )
        return cls(
            record.spread_dt_s,
            np.asarray(record.person_spread_m2, dtype=float),
            np.asarray(record.person_spread_dof, dtype=float),
            np.asarray(record.skill_covariances_m2, dtype=float),
            np.asarray(record.observed_information_m2, dtype=float),
            np.asarray(record.observed_information_vector, dtype=float),
            observations,
        )


def min_training_ticks(dmp_config: DMPConfig) -> int:
    """The fewest ticks a repetition needs for :func:`train` to fit its DMP.

    :meth:`DMP.fit` needs three samples for second derivatives and, with the
    default forcing objective and Savitzky-Golay derivatives, at least
    ``savgol_window`` samples (21 by default: 40 ms at 2 ms ticks).

    Parameters
    ----------
    dmp_config : the DMP options training uses.

    Returns
    -------
    int
        The minimum number of ticks.
    """
    needed = 3
    if dmp_config.objective == "forcing" and dmp_config.derivative == "savgol":
        needed = max(needed, dmp_config.savgol_window)
    return needed


def phase_grid(reference_ticks: int, tick_s: float, grid_s: float) -> FloatArray:
    """The phases (G,) of the spread's grid over a model of ``reference_ticks`` ticks: uniform, about ``grid_s``
    apart, from 0 to the model's end."""
    duration = (reference_ticks - 1) * tick_s
    return np.linspace(0.0, duration, max(2, int(round(duration / grid_s)) + 1))


def on_phase_grid(tick_phase_s: FloatArray, values: FloatArray, grid: FloatArray) -> FloatArray:
    """A repetition's per-tick ``values`` (n, ...) where its non-decreasing phase map (n,) reaches each phase of
    ``grid`` (G,) -> (G, ...)."""
    return interpolate_ticks(values, reaching_ticks(np.asarray(tick_phase_s, dtype=float), grid))


def tick_information(points: FloatArray, information: FloatArray, valid: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """Each tick's data-only information: ``Lambda = sum L`` (n, 3, 3) and ``eta = sum L p`` (n, 3) of its
    valid measurements, from (n, K, 3) points, (n, K, 3, 3) information and (n, K) validity."""
    info = np.where(np.asarray(valid)[..., None, None], information, 0.0)
    vector = np.einsum("nkij,nkj->ni", info, np.where(np.asarray(valid)[..., None], points, 0.0))
    return info.sum(axis=1), vector


def spread_and_mean(
    history: Sequence[ModelRecord],
    information: FloatArray,
    information_vector: FloatArray,
    observations: PhaseObservations,
    fallback_mean_m: FloatArray,
    grid_s: float,
    settings: ModelSettings,
) -> tuple[SpreadSummary, FloatArray]:
    """The spread and the skill's mean (G, 3) over the previous repetitions ``history`` (their records; those
    without a spread, or on another grid, are left out) and this one's data on the grid and observations.

    ``fallback_mean_m`` (G, 3) is where the mean stays in directions no repetition measured (this repetition's
    fused estimate: its prior there).
    """
    G = information.shape[0]
    previous = [
        s
        for r in sorted(history, key=lambda r: r.repetition)
        if (s := SpreadSummary.of_record(r)) is not None and s.information_m2.shape[0] == G
    ]
    lam = np.stack([*(s.information_m2 for s in previous), information])
    eta = np.stack([*(s.information_vector for s in previous), information_vector])
    estimate = estimate_spread(
        lam,
        eta,
        [*(s.observations for s in previous), observations],
        grid_s,
        settings.spread_prior_m,
        settings.spread_prior_weight,
        int(round(settings.spread_smoothing_s / grid_s)),
        settings.spread_floor_m,
        fallback_mean_m,
        np.broadcast_to(settings.sigma0_m**2 * np.eye(3), (G, 3, 3)),
    )
    return SpreadSummary(
        grid_s,
        estimate.spread_m2,
        estimate.dof,
        estimate.mean_covariance_m2,
        information,
        information_vector,
        observations,
    ), estimate.mean_m


def train(
    skill: str,
    repetition: int,
    stamp_ns: int,
    t: FloatArray,
    estimate: FloatArray,
    P: FloatArray,
    measured: np.ndarray,
    dmp_config: DMPConfig,
    phase_map_s: FloatArray | None = None,
    tick_s: float | None = None,
    model: ModelSettings | None = None,
    spread: SpreadSummary | None = None,
) -> ModelRecord:
    """Train the DMP and keep only what the next repetition needs.

    Returns the record of W (the DMP), P(t), the fit residual, the statistics and (with ``spread``) the
    person's spread.

    Parameters
    ----------
    t : (N,) the DMP's time of each sample.
    estimate : (N, 3) what the DMP learns (the fused estimate, or the skill's mean); ``P`` (N, 3, 3) the
        repetition's fused covariance.
    measured : (n,) measurements at each of the repetition's own ticks.
    dmp_config : the DMP options.
    phase_map_s : (n,) an aligned repetition's phase map; ``estimate`` and ``P`` are then on the
        reference ticks and ``t`` is their time scaled to the repetition's own duration.
    tick_s : the tick of ``P`` (default ``t[1] - t[0]``; required with a phase map).
    model : the model settings the next repetition's covariance is built with (kept in the record).
    spread : the spread, the skill's covariance and this repetition's data on the phase grid.

    Raises
    ------
    ValueError
        With fewer than :func:`min_training_ticks` ticks (naming both numbers).
    """
    minimum = min_training_ticks(dmp_config)
    if t.shape[0] < minimum:
        raise ValueError(
            f"a repetition of {t.shape[0]} ticks is too short to train a DMP: at least {minimum} are needed"
        )
    dmp = DMP.fit(t, estimate, dmp_config)
    residual = dmp.residual(t, estimate)
    det = np.linalg.det(P)
    tick = float(t[1] - t[0]) if tick_s is None else tick_s
    ticks = int(measured.shape[0])
    # Without the spread, the repetition's P is the skill's uncertainty too (the paper's model).
    skill_covariance = P if spread is None else spread.skill_covariance_m2
    stats = RepetitionStats(
        ticks=ticks,
        measured_ticks=int(np.count_nonzero(measured)),
        duration_s=float(t[-1]) if phase_map_s is None else (ticks - 1) * tick,
        mean_det_P=float(det.mean()),
        max_det_P=float(det.max()),
        skill_uncertainty_m=typical_size_m(skill_covariance),
        person_spread_m=None if spread is None else spread_rms_m(spread.spread_m2),
        person_spread_dof=None if spread is None else float(spread.dof.mean()),
    )
    fields = (
        {}
        if spread is None
        else {
            "spread_dt_s": spread.grid_s,
            "person_spread_m2": _rows(spread.spread_m2),
            "person_spread_dof": spread.dof.tolist(),
            "skill_covariances_m2": _rows(spread.skill_covariance_m2),
            "observed_information_m2": _rows(spread.information_m2),
            "observed_information_vector": [tuple(v) for v in spread.information_vector.tolist()],
            "observed_phase_s": spread.observations.phase_s.tolist(),
            "observed_points_m": [tuple(p) for p in spread.observations.points_m.tolist()],
            "observed_covariances_m2": _rows(spread.observations.covariance_m2),
        }
    )
    return ModelRecord(
        stamp_ns=stamp_ns,
        frame_id="base",
        skill=skill,
        repetition=repetition,
        dmp=dmp.to_record(),
        covariance_dt_s=tick,
        covariances_m2=[tuple(map(tuple, p)) for p in P.tolist()],
        fit_residual_m=[tuple(r) for r in residual.tolist()],
        stats=stats,
        phase_map_s=[] if phase_map_s is None else np.asarray(phase_map_s, dtype=float).tolist(),
        model=model,
        **fields,
    )


def _rows(matrices: FloatArray) -> list[tuple[tuple[float, ...], ...]]:
    symmetric = 0.5 * (matrices + np.swapaxes(matrices, -1, -2))
    return [tuple(map(tuple, m)) for m in symmetric.tolist()]
