"""Training at the end of a repetition: the DMP on the fused estimate, and the model record it is kept as."""

from __future__ import annotations

import numpy as np

from laif.common.dmp import DMP, DMPConfig
from laif.common.geometry import FloatArray
from laif.common.messages import ModelRecord, RepetitionStats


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


def train(skill: str, repetition: int, stamp_ns: int, t: FloatArray, estimate: FloatArray, P: FloatArray,
          measured: np.ndarray, dmp_config: DMPConfig, phase_map_s: FloatArray | None = None,
          tick_s: float | None = None) -> ModelRecord:
    """Train the DMP on a repetition's fused estimate and keep only what the next repetition needs.

    Returns the record of W (the DMP), P(t), the fit residual and the statistics.

    Parameters
    ----------
    t : (N,) the DMP's time of each sample.
    estimate : (N, 3) the fused estimate; ``P`` (N, 3, 3) its covariance.
    measured : (n,) measurements at each of the repetition's own ticks.
    dmp_config : the DMP options.
    phase_map_s : (n,) an aligned repetition's phase map; ``estimate`` and ``P`` are then on the
        reference ticks and ``t`` is their time scaled to the repetition's own duration.
    tick_s : the tick of ``P`` (default ``t[1] - t[0]``; required with a phase map).

    Raises
    ------
    ValueError
        With fewer than :func:`min_training_ticks` ticks (naming both numbers).
    """
    minimum = min_training_ticks(dmp_config)
    if t.shape[0] < minimum:
        raise ValueError(f"a repetition of {t.shape[0]} ticks is too short to train a DMP: "
                         f"at least {minimum} are needed")
    dmp = DMP.fit(t, estimate, dmp_config)
    residual = dmp.residual(t, estimate)
    det = np.linalg.det(P)
    tick = float(t[1] - t[0]) if tick_s is None else tick_s
    ticks = int(measured.shape[0])
    stats = RepetitionStats(ticks=ticks, measured_ticks=int(np.count_nonzero(measured)),
                            duration_s=float(t[-1]) if phase_map_s is None else (ticks - 1) * tick,
                            mean_det_P=float(det.mean()), max_det_P=float(det.max()))
    return ModelRecord(
        stamp_ns=stamp_ns, frame_id="base", skill=skill, repetition=repetition, dmp=dmp.to_record(),
        covariance_dt_s=tick, covariances_m2=[tuple(map(tuple, p)) for p in P.tolist()],
        fit_residual_m=[tuple(r) for r in residual.tolist()], stats=stats,
        phase_map_s=[] if phase_map_s is None else np.asarray(phase_map_s, dtype=float).tolist(),
    )
