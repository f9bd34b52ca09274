"""Where in the model a running repetition is: a grid filter over phase and phase rate.

The model of a repetition is a path ``x1(tau)`` with covariance ``Q(tau)`` on
its *reference time* ``tau`` in ``[0, T]`` (the time axis of the repetition
that defined it). A person repeating the motion follows it at their own pace:
``tau = phi(t)``, with ``phi`` monotone but not the identity. The state is
``(phi, r)``, phase and rate ``r = dphi/dt``, on a grid:

- phase cells of ``cell_s`` from ``-late_start_max_s`` to ``T``. A negative
  phase is the hand still at rest at the start (``x1(tau < 0) = x1(0)``), so a
  late start is a negative initial phase at the usual rate, and an early
  start a positive one; past ``T`` the mass stays in the last cell (at rest
  at the goal);
- rate cells from 0 (a pause) to ``rate_max``.

Between two observations, ``dt`` apart, the belief moves by the transition
``A = J Bphi Br S``: ``S`` shifts each rate row by ``r dt`` (split linearly
between two cells), ``Br`` and ``Bphi`` are random walks of the rate and the
phase (mass-conserving three-point blurs, repeated so each pass moves at most
a quarter of a cell's mass), and ``J`` re-draws the rate with probability
``rate_jump_per_s dt`` (a pause, or a sudden change of pace). An observation
``p`` with information ``L`` (rank 2 when its depth is missing) weighs each
phase cell by its likelihood under ``p ~ N(x1(tau), Q(tau) + s^2 I + L^-1)``;
in information form, up to a factor common to all cells::

    log l(tau) = -1/2 d^T (I + L Q')^-1 L d - w/2 log det(I + L Q'),
    d = p - x1(tau),  Q' = Q(tau) + s^2 I,

``s = model_floor_m`` allowing for the person's own spatial variation, ``w = log_det_weight`` (1: the
Gaussian's normalisation; less: see :class:`PhaseModel`), and ``Q`` on the grid the
harmonic mean of the model's over ``covariance_window_s`` (see :class:`PhaseModel`: a tick where the
previous repetition had no depth must not repel the phase).

The live filter (:class:`PhaseFilter`) is causal and cheap (one observation
is ``O(rates x cells)``, one compiled call); :func:`smooth_phase` runs the same model forward and
backward over a finished repetition (``gamma_k ~ alpha_k beta_k`` with
``beta_{k-1} = A_k^T (l_k beta_k)``) for the best phase map given all of its
observations. Every operator has its adjoint here; the tests check
``<A x, y> = <x, A^T y>``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from laif.common.geometry import FloatArray

# Reassociation lets the sums vectorise; no assumption that values are finite (fastmath's nnan, ninf).
_compiled = njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract", "arcp", "nsz"})
# One blur pass moves at most this fraction of a cell's mass to each neighbour (keeps it positive).
_MAX_BLUR_FRACTION = 0.25


class PhaseSettings(BaseModel):
    """The phase model of :mod:`laif.common.phase`; rates are model seconds per second."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cell_s: float = Field(default=0.04, gt=0, description="Phase grid resolution (reference seconds).")
    rate_max: float = Field(default=2.0, gt=0)
    rate_cells: int = Field(default=11, ge=3)
    rate_prior_mean: float = Field(default=1.0, gt=0)
    rate_prior_std: float = Field(default=0.35, gt=0)
    rate_walk_per_sqrt_s: float = Field(default=0.3, ge=0, description="Random walk of the rate.")
    phase_walk_s_per_sqrt_s: float = Field(default=0.05, ge=0, description="Random walk of the phase.")
    rate_jump_per_s: float = Field(default=0.2, ge=0, description="Rate of sudden pace changes and pauses.")
    pause_weight: float = Field(default=0.3, ge=0, le=1, description="Share of a jump that lands on rate 0.")
    late_start_max_s: float = Field(default=2.0, ge=0, description="Longest wait at rest after the start signal.")
    start_sigma_s: float = Field(default=0.2, gt=0, description="Spread of a start on the signal.")
    start_anywhere_weight: float = Field(
        default=0.3,
        ge=0,
        le=1,
        description="Share of the start belief spread evenly over the whole window "
        "[-late_start_max_s, early_start_max_s]; the rest is on the signal.",
    )
    early_start_max_s: float = Field(default=0.5, ge=0, description="Most model time done before the start signal.")
    model_floor_m: float = Field(default=0.005, gt=0, description="Std added to Q: the person's own variation.")
    covariance_window_s: float = Field(
        default=0.1,
        ge=0,
        description="Half-width of the window over which the likelihood averages the model's "
        "information Q^-1 (0: each cell's own Q); see PhaseModel.",
    )
    log_det_weight: float = Field(
        default=0.1,
        ge=0,
        le=1,
        description="Weight of the likelihood's normalisation -1/2 log det(I + L Q') per "
        "observation (1: the Gaussian's); see PhaseModel.",
    )
    end_radius_m: float = Field(
        default=0.003, gt=0, description="The end: the phases from which on the model stays this close to its goal."
    )


@dataclass(frozen=True)
class PhaseModel:
    """The model and the phase dynamics on the filter's grid (C phase cells, R rate cells).

    Attributes
    ----------
    phase_s : (C,) cell centres, reference seconds, from ``-late_start_max_s`` to ``T``.
    mean_m : (C, 3) ``x1`` at the cells (clamped to ``[0, T]``).
    covariance_m2 : (C, 3, 3) ``Q' = Q_w + s^2 I`` at the cells, ``Q_w^-1`` the mean of ``Q^-1`` over the
        ticks within ``covariance_window_s`` of the cell (see below): the likelihood weighs with ``Q'``, and
        :func:`smooth_phase` moment-matches ``Q_w``.
    information_m2 : (C, 3, 3) ``Q'^-1``; log_det_covariance : (C,) ``log det Q'``.
    floor_m2 : ``s^2``.
    rate : (R,) rate cells, from 0.
    duration_s : ``T``.
    cell_s : phase cell width.
    rate_walk_cells2_per_s, phase_walk_cells2_per_s : random-walk variances per second, in cells^2.
    rate_jump_per_s : rate of jumps.
    jump_target : (R,) where a jump sends the rate: a pause with ``pause_weight``, else the rate prior.
    initial_belief : (R, C) the belief at the start signal: the rate prior times the start's phase (a
        normal of ``start_sigma_s`` about 0 mixed with a uniform over ``[-late_start_max_s,
        early_start_max_s]``).
    end_from : first cell of the end (see ``end_radius_m``).

    Why the cells average information. ``Q`` at one tick is the previous repetition's fused
    covariance there (plus the fit's residual): where that repetition had no depth, it keeps the first
    repetition's ``sigma0`` (100 m) along the ray, while ``x1`` there is the DMP's smooth interpolation of
    its neighbours, known to about their precision. The likelihood's normalisation ``-1/2 log det(I + L
    Q')`` charges such a cell several nats per observation, whatever is observed; a stretch of them makes a
    belief that moves with the person lose to one parked on a confident cell (the phase locks). The
    harmonic mean over a window about as wide as the DMP's kernels gives a hole its neighbours' precision
    and leaves a smooth ``Q`` as it is (a uniform one exactly). The prior that fusion takes from a phase
    posterior uses the same ``Q_w``: with the tick's own ``Q`` an uncertain phase would spread a hole's
    100 m over every tick whose posterior touches it.

    Why the normalisation is weighed down (``log_det_weight``, 0.1). Where ``Q'`` is much wider than an
    observation's noise (the usual case: fusion's conservative camera model leaves ``Q`` tens of mm wide
    sideways and up to metres along the previous camera's rays, against a few mm for an observation), the
    term ``-1/2 log det(I + L Q')`` hardly depends on what is observed: it ranks the cells by how confident
    the model is there, and charges that rank again at every observation (14-30 a second), as if the
    model's error were drawn afresh each time while it is one smooth error of the path. A stretch that the
    previous repetition saw badly (seconds long: occluded, without depth) loses about 1.4 nats per
    observation to the confident cells before it, which the fit term (a fraction of a nat there) cannot
    repay: the phase parks before the stretch while the person goes through it (measured on the demo's
    occlusion run: 54 mm of live error there with weight 1, 6 mm with 0.1). A weight of about one
    observation per correlation time of the model's error keeps the preference for a confident cell where
    the fit is equal, without letting it outvote the fit.
    """

    phase_s: FloatArray
    mean_m: FloatArray
    covariance_m2: FloatArray
    information_m2: FloatArray
    log_det_covariance: FloatArray
    floor_m2: float
    rate: FloatArray
    duration_s: float
    cell_s: float
    rate_walk_cells2_per_s: float
    phase_walk_cells2_per_s: float
    rate_jump_per_s: float
    jump_target: FloatArray
    initial_belief: FloatArray
    end_from: int
    log_det_weight: float = 1.0

    @classmethod
    def from_model(cls, x1: FloatArray, Q: FloatArray, tick_s: float, settings: PhaseSettings) -> PhaseModel:
        """The phase model of a path ``x1`` (N, 3) with covariances ``Q`` (N, 3, 3) on ticks of ``tick_s``."""
        x1, Q = np.asarray(x1, dtype=float), np.asarray(Q, dtype=float)
        if x1.ndim != 2 or x1.shape[1] != 3 or x1.shape[0] < 2 or Q.shape != (x1.shape[0], 3, 3):
            raise ValueError(f"x1 must be (N >= 2, 3) and Q (N, 3, 3), got {x1.shape} and {Q.shape}")
        duration = (x1.shape[0] - 1) * tick_s
        first = -settings.late_start_max_s
        cells = int(math.ceil((duration - first) / settings.cell_s)) + 1
        phase = first + settings.cell_s * np.arange(cells)
        phase[-1] = min(phase[-1], duration)
        index = np.clip(np.rint(phase / tick_s).astype(int), 0, x1.shape[0] - 1)
        rate = np.linspace(0.0, settings.rate_max, settings.rate_cells)
        prior = rate_prior(rate, settings)
        target = (1.0 - settings.pause_weight) * prior
        target[0] += settings.pause_weight
        in_window = (phase >= first - 1e-12) & (phase <= settings.early_start_max_s)
        on_signal = in_window * np.exp(-0.5 * (phase / settings.start_sigma_s) ** 2)
        start = (
            settings.start_anywhere_weight * in_window / in_window.sum()
            + (1.0 - settings.start_anywhere_weight) * on_signal / on_signal.sum()
        )
        covariance = window_covariance(
            Q, index, int(round(settings.covariance_window_s / tick_s))
        ) + settings.model_floor_m**2 * np.eye(3)
        return cls(
            phase_s=phase,
            mean_m=np.ascontiguousarray(x1[index]),
            covariance_m2=covariance,
            information_m2=np.linalg.inv(covariance),
            log_det_covariance=np.linalg.slogdet(covariance)[1],
            log_det_weight=settings.log_det_weight,
            floor_m2=settings.model_floor_m**2,
            rate=rate,
            duration_s=duration,
            cell_s=settings.cell_s,
            rate_walk_cells2_per_s=settings.rate_walk_per_sqrt_s**2 / (rate[1] - rate[0]) ** 2,
            phase_walk_cells2_per_s=settings.phase_walk_s_per_sqrt_s**2 / settings.cell_s**2,
            rate_jump_per_s=settings.rate_jump_per_s,
            jump_target=target,
            initial_belief=prior[:, None] * start[None, :],
            end_from=_end_cell(x1[index], settings.end_radius_m),
        )


def window_mean(values: FloatArray, index: FloatArray, half_width: int) -> FloatArray:
    """(C, ...) the mean of ``values`` (N, ...) over ticks ``index - half_width .. index + half_width`` (cut
    at the ends) for each of the (C,) tick ``index``."""
    values = np.asarray(values, dtype=float)
    low = np.clip(np.asarray(index) - half_width, 0, values.shape[0] - 1)
    high = np.clip(np.asarray(index) + half_width + 1, 1, values.shape[0])
    return np.stack([values[a:b].mean(axis=0) for a, b in zip(low, high, strict=True)])


def window_covariance(Q: FloatArray, index: FloatArray, half_width: int) -> FloatArray:
    """(C, 3, 3) the harmonic mean ``(mean Q^-1)^-1`` of the SPD ``Q`` (N, 3, 3) over the ticks within
    ``half_width`` of each (C,) tick ``index``: SPD, at most the arithmetic mean (Loewner order), and ``Q``
    itself where ``Q`` is constant over the window."""
    return np.linalg.inv(window_mean(np.linalg.inv(Q), index, half_width))


def _end_cell(mean_m: FloatArray, radius_m: float) -> int:
    """The first of the (C, 3) cells from which on the model stays within ``radius_m`` of its last point."""
    away = np.flatnonzero(np.linalg.norm(mean_m - mean_m[-1], axis=1) > radius_m)
    return int(away[-1]) + 1 if away.size else 0


def rate_prior(rate: FloatArray, settings: PhaseSettings) -> FloatArray:
    """(R,) the rate distribution of the start: a normal around ``rate_prior_mean`` on the (R,) rate cells."""
    weights = np.exp(-0.5 * ((rate - settings.rate_prior_mean) / settings.rate_prior_std) ** 2)
    return weights / weights.sum()


class PhaseEstimate(NamedTuple):
    """The filter's belief summarised.

    Attributes
    ----------
    t_s : time of the belief, since the start signal.
    phase_s : posterior mean of the reference time (negative phases count as 0).
    phase_std_s : its standard deviation.
    rate : posterior mean rate.
    end_probability : belief mass at the model's end (within ``end_radius_m`` of its goal).
    """

    t_s: float
    phase_s: float
    phase_std_s: float
    rate: float
    end_probability: float


@_compiled
def _blur(variance_cells2: float) -> tuple[int, float]:
    """Passes and fraction of a three-point blur of total variance ``variance_cells2``."""
    if variance_cells2 <= 0.0:
        return 0, 0.0
    passes = int(math.ceil(variance_cells2 / (2.0 * _MAX_BLUR_FRACTION)))
    return passes, variance_cells2 / (2.0 * passes)


@_compiled
def _shift(belief: FloatArray, shift_cells: FloatArray, adjoint: bool, out: FloatArray) -> None:
    rates, cells = belief.shape
    for j in range(rates):
        whole = int(math.floor(shift_cells[j]))
        fraction = shift_cells[j] - whole
        if adjoint:
            for c in range(cells):
                out[j, c] = (1.0 - fraction) * belief[j, min(c + whole, cells - 1)] + fraction * belief[
                    j, min(c + whole + 1, cells - 1)
                ]
        else:
            out[j, :] = 0.0
            for c in range(cells):
                mass = belief[j, c]
                out[j, min(c + whole, cells - 1)] += (1.0 - fraction) * mass
                out[j, min(c + whole + 1, cells - 1)] += fraction * mass


@_compiled
def _blur_pass(source: FloatArray, fraction: float, along_rates: bool, out: FloatArray) -> None:
    """One three-point blur pass (symmetric: its own adjoint) along an axis; mass at an edge stays."""
    rates, cells = source.shape
    keep = 1.0 - 2.0 * fraction
    for j in range(rates):
        for c in range(cells):
            centre = source[j, c]
            if along_rates:
                before = source[j - 1, c] if j > 0 else centre
                after = source[j + 1, c] if j < rates - 1 else centre
            else:
                before = source[j, c - 1] if c > 0 else centre
                after = source[j, c + 1] if c < cells - 1 else centre
            out[j, c] = keep * centre + fraction * (before + after)


@_compiled
def _jump(belief: FloatArray, probability: float, target: FloatArray, adjoint: bool) -> None:
    """In place: keep ``1 - probability`` of the belief, send the rest to ``target`` rates (or the adjoint)."""
    rates, cells = belief.shape
    for c in range(cells):
        total = 0.0
        for j in range(rates):
            total += (target[j] if adjoint else 1.0) * belief[j, c]
        for j in range(rates):
            belief[j, c] = (1.0 - probability) * belief[j, c] + probability * total * (1.0 if adjoint else target[j])


@_compiled
def _transition(
    belief: FloatArray,
    dt_s: float,
    rate: FloatArray,
    cell_s: float,
    rate_walk_cells2_per_s: float,
    phase_walk_cells2_per_s: float,
    jump_per_s: float,
    target: FloatArray,
    adjoint: bool,
) -> FloatArray:
    """``A belief`` (or ``A^T belief``) for a step of ``dt_s``, operator by operator: the reference that
    :func:`_forward` computes in two sweeps, and the adjoint."""
    rate_passes, rate_fraction = _blur(rate_walk_cells2_per_s * dt_s)
    phase_passes, phase_fraction = _blur(phase_walk_cells2_per_s * dt_s)
    jump = -math.expm1(-jump_per_s * dt_s)
    shift_cells = rate * (dt_s / cell_s)
    current = np.empty_like(belief)
    spare = np.empty_like(belief)
    if adjoint:
        current[:, :] = belief
        _jump(current, jump, target, True)
    else:
        _shift(belief, shift_cells, False, current)
    for _ in range(phase_passes if adjoint else rate_passes):
        _blur_pass(current, phase_fraction if adjoint else rate_fraction, not adjoint, spare)
        current, spare = spare, current
    for _ in range(rate_passes if adjoint else phase_passes):
        _blur_pass(current, rate_fraction if adjoint else phase_fraction, adjoint, spare)
        current, spare = spare, current
    if adjoint:
        _shift(current, shift_cells, True, spare)
        return spare
    _jump(current, jump, target, False)
    return current


@_compiled
def _shift_row(source: FloatArray, whole: int, fraction: float, out: FloatArray) -> None:
    """One rate row shifted by ``whole + fraction`` cells (a gather): cell ``k`` receives ``1 - fraction``
    of cell ``k - whole`` and ``fraction`` of ``k - whole - 1``; the last cell keeps all that reaches it."""
    last = source.size - 1
    for k in range(min(whole, last)):
        out[k] = 0.0
    if whole < last:
        out[whole] = (1.0 - fraction) * source[0]
    for k in range(whole + 1, last):
        out[k] = (1.0 - fraction) * source[k - whole] + fraction * source[k - whole - 1]
    tail = fraction * source[last - whole - 1] if last - whole - 1 >= 0 else 0.0
    for c in range(max(last - whole, 0), last + 1):
        tail += source[c]
    out[last] = tail


@_compiled
def _blur_row(source: FloatArray, fraction: float, out: FloatArray) -> None:
    """One three-point blur pass along a row (as :func:`_blur_pass` along the phase)."""
    last = source.size - 1
    keep = 1.0 - 2.0 * fraction
    out[0] = keep * source[0] + fraction * (source[0] + source[min(1, last)])
    for c in range(1, last):
        out[c] = keep * source[c] + fraction * (source[c - 1] + source[c + 1])
    if last > 0:
        out[last] = keep * source[last] + fraction * (source[last - 1] + source[last])


@_compiled
def _blur_rates_and_jump(
    source: FloatArray, fraction: float, jump: float, target: FloatArray, totals: FloatArray, out: FloatArray
) -> None:
    """One blur pass along the rates, then the jump with the column ``totals`` (which the blur keeps)."""
    rates, cells = source.shape
    keep = 1.0 - 2.0 * fraction
    for j in range(rates):
        before = max(j - 1, 0)
        after = min(j + 1, rates - 1)
        arrive = jump * target[j]
        for c in range(cells):
            blurred = keep * source[j, c] + fraction * (source[before, c] + source[after, c])
            out[j, c] = (1.0 - jump) * blurred + arrive * totals[c]


@_compiled
def _forward(
    belief: FloatArray,
    dt_s: float,
    rate: FloatArray,
    cell_s: float,
    rate_walk_cells2_per_s: float,
    phase_walk_cells2_per_s: float,
    jump_per_s: float,
    target: FloatArray,
) -> FloatArray:
    """``A belief`` in two sweeps, equal to :func:`_transition` up to rounding.

    The blurs along the two axes commute (``X -> M_r X M_phi^T``), so ``A = J Br Bphi S``: the first sweep
    shifts and blurs each rate row along the phase and sums the columns (``Br`` keeps them, so they are
    the jump's totals); the second blurs along the rates and jumps.
    """
    rates, cells = belief.shape
    rate_passes, rate_fraction = _blur(rate_walk_cells2_per_s * dt_s)
    phase_passes, phase_fraction = _blur(phase_walk_cells2_per_s * dt_s)
    jump = -math.expm1(-jump_per_s * dt_s)
    first = np.empty_like(belief)
    second = np.empty_like(belief)
    totals = np.zeros(cells)
    for j in range(rates):
        shift = rate[j] * (dt_s / cell_s)
        whole = int(math.floor(shift))
        _shift_row(belief[j], whole, shift - whole, first[j])
        for p in range(phase_passes):
            if p % 2 == 0:
                _blur_row(first[j], phase_fraction, second[j])
            else:
                _blur_row(second[j], phase_fraction, first[j])
        moved = second[j] if phase_passes % 2 == 1 else first[j]
        for c in range(cells):
            totals[c] += moved[c]
    source, out = (second, first) if phase_passes % 2 == 1 else (first, second)
    for p in range(rate_passes - 1):
        if p % 2 == 0:
            _blur_rates_and_jump(source, rate_fraction, 0.0, target, totals, out)
        else:
            _blur_rates_and_jump(out, rate_fraction, 0.0, target, totals, source)
    if rate_passes > 1 and rate_passes % 2 == 0:
        source, out = out, source
    _blur_rates_and_jump(source, rate_fraction if rate_passes > 0 else 0.0, jump, target, totals, out)
    return out


def transition(belief: FloatArray, model: PhaseModel, dt_s: float, adjoint: bool = False) -> FloatArray:
    """``A belief`` (or ``A^T belief``) for a step of ``dt_s`` >= 0; (R, C) -> (R, C). The forward step is the
    live filter's (:func:`_forward`), the adjoint the operator-by-operator one."""
    belief = np.asarray(belief, dtype=float)
    if adjoint:
        return _transition(
            belief,
            float(dt_s),
            model.rate,
            model.cell_s,
            model.rate_walk_cells2_per_s,
            model.phase_walk_cells2_per_s,
            model.rate_jump_per_s,
            model.jump_target,
            True,
        )
    return _forward(
        belief,
        float(dt_s),
        model.rate,
        model.cell_s,
        model.rate_walk_cells2_per_s,
        model.phase_walk_cells2_per_s,
        model.rate_jump_per_s,
        model.jump_target,
    )


@_compiled
def _log_likelihood(
    point: FloatArray,
    information: FloatArray,
    mean: FloatArray,
    model_information: FloatArray,
    log_det_covariance: FloatArray,
    log_det_weight: float,
) -> FloatArray:
    """Per cell, by the matrix inversion lemma with ``M = Q'^-1 + L`` (SPD even for a rank-2 ``L``)::

    d^T (I + L Q')^-1 L d = d^T L d - (L d)^T M^-1 (L d),   det(I + L Q') = det M det Q'.
    """
    cells = mean.shape[0]
    out = np.empty(cells)
    l00, l01, l02 = (
        information[0, 0],
        0.5 * (information[0, 1] + information[1, 0]),
        0.5 * (information[0, 2] + information[2, 0]),
    )
    l11, l12, l22 = information[1, 1], 0.5 * (information[1, 2] + information[2, 1]), information[2, 2]
    for c in range(cells):
        d0 = point[0] - mean[c, 0]
        d1 = point[1] - mean[c, 1]
        d2 = point[2] - mean[c, 2]
        y0 = l00 * d0 + l01 * d1 + l02 * d2
        y1 = l01 * d0 + l11 * d1 + l12 * d2
        y2 = l02 * d0 + l12 * d1 + l22 * d2
        m00 = model_information[c, 0, 0] + l00
        m01 = model_information[c, 0, 1] + l01
        m02 = model_information[c, 0, 2] + l02
        m11 = model_information[c, 1, 1] + l11
        m12 = model_information[c, 1, 2] + l12
        m22 = model_information[c, 2, 2] + l22
        # adjugate of the symmetric M
        a00 = m11 * m22 - m12 * m12
        a01 = m02 * m12 - m01 * m22
        a02 = m01 * m12 - m02 * m11
        a11 = m00 * m22 - m02 * m02
        a12 = m01 * m02 - m00 * m12
        a22 = m00 * m11 - m01 * m01
        det = m00 * a00 + m01 * a01 + m02 * a02
        inner = (
            y0 * (a00 * y0 + a01 * y1 + a02 * y2)
            + y1 * (a01 * y0 + a11 * y1 + a12 * y2)
            + y2 * (a02 * y0 + a12 * y1 + a22 * y2)
        ) / det
        out[c] = -0.5 * (d0 * y0 + d1 * y1 + d2 * y2 - inner) - 0.5 * log_det_weight * (
            math.log(det) + log_det_covariance[c]
        )
    return out


def log_likelihood(model: PhaseModel, point: FloatArray, information: FloatArray) -> FloatArray:
    """(C,) log-likelihood of an observation at every phase cell, up to a constant common to all cells (the
    normalisation weighed by ``model.log_det_weight``).

    Parameters
    ----------
    point : (3,) observed position, world frame.
    information : (3, 3) its PSD information matrix (rank 2 without depth).
    """
    return _log_likelihood(
        np.asarray(point, dtype=float),
        np.asarray(information, dtype=float),
        model.mean_m,
        model.information_m2,
        model.log_det_covariance,
        model.log_det_weight,
    )


@_compiled
def _weigh(belief: FloatArray, log_l: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The belief times the likelihood, normalised (unchanged if the product vanishes), and the likelihood."""
    rates, cells = belief.shape
    top = log_l.max()
    likelihood = np.empty(cells)
    for c in range(cells):
        likelihood[c] = math.exp(log_l[c] - top)
    weighted = np.empty_like(belief)
    total = 0.0
    for j in range(rates):
        for c in range(cells):
            weighted[j, c] = belief[j, c] * likelihood[c]
            total += weighted[j, c]
    if total > 0.0:
        scale = 1.0 / total
        for j in range(rates):
            for c in range(cells):
                weighted[j, c] *= scale
    else:
        weighted[:, :] = belief
    return weighted, likelihood


@_compiled
def _moments(
    over_phase: FloatArray, over_rate: FloatArray, phase_s: FloatArray, rate: FloatArray, end_from: int
) -> tuple[float, float, float, float]:
    """Mean and std of the phase (negative phases count as 0), mean rate, mass from cell ``end_from`` on,
    from the belief's (C,) and (R,) marginals."""
    mean = 0.0
    for c in range(over_phase.size):
        mean += over_phase[c] * max(phase_s[c], 0.0)
    variance = 0.0
    end = 0.0
    for c in range(over_phase.size):
        variance += over_phase[c] * (max(phase_s[c], 0.0) - mean) ** 2
        if c >= end_from:
            end += over_phase[c]
    mean_rate = 0.0
    for j in range(over_rate.size):
        mean_rate += over_rate[j] * rate[j]
    return mean, math.sqrt(max(variance, 0.0)), mean_rate, end


@_compiled
def _summary(
    belief: FloatArray, phase_s: FloatArray, rate: FloatArray, end_from: int
) -> tuple[float, float, float, float]:
    """Mean and std of the phase (negative phases count as 0), mean rate, mass from cell ``end_from`` on."""
    rates, cells = belief.shape
    over_phase = np.zeros(cells)
    over_rate = np.zeros(rates)
    for j in range(rates):
        row = 0.0
        for c in range(cells):
            over_phase[c] += belief[j, c]
            row += belief[j, c]
        over_rate[j] = row
    return _moments(over_phase, over_rate, phase_s, rate, end_from)


@_compiled
def _weigh_and_summarise(
    belief: FloatArray, log_l: FloatArray, phase_s: FloatArray, rate: FloatArray, end_from: int
) -> tuple[FloatArray, float, float, float, float]:
    """:func:`_weigh` then :func:`_summary`, with the marginals taken in the weighing's sweep."""
    rates, cells = belief.shape
    top = log_l.max()
    likelihood = np.empty(cells)
    for c in range(cells):
        likelihood[c] = math.exp(log_l[c] - top)
    weighted = np.empty_like(belief)
    over_phase = np.zeros(cells)
    over_rate = np.zeros(rates)
    total = 0.0
    for j in range(rates):
        row = 0.0
        for c in range(cells):
            mass = belief[j, c] * likelihood[c]
            weighted[j, c] = mass
            over_phase[c] += mass
            row += mass
        over_rate[j] = row
        total += row
    if not total > 0.0:
        weighted[:, :] = belief
        phase, std, mean_rate, end = _summary(belief, phase_s, rate, end_from)
        return weighted, phase, std, mean_rate, end
    scale = 1.0 / total
    for j in range(rates):
        over_rate[j] *= scale
        for c in range(cells):
            weighted[j, c] *= scale
    for c in range(cells):
        over_phase[c] *= scale
    phase, std, mean_rate, end = _moments(over_phase, over_rate, phase_s, rate, end_from)
    return weighted, phase, std, mean_rate, end


@_compiled
def _observe(
    belief: FloatArray,
    dt_s: float,
    rate: FloatArray,
    cell_s: float,
    rate_walk_cells2_per_s: float,
    phase_walk_cells2_per_s: float,
    jump_per_s: float,
    target: FloatArray,
    point: FloatArray,
    information: FloatArray,
    mean: FloatArray,
    model_information: FloatArray,
    log_det_covariance: FloatArray,
    log_det_weight: float,
    phase_s: FloatArray,
    end_from: int,
) -> tuple[FloatArray, float, float, float, float]:
    """One live update in one call: the transition over ``dt_s`` (none if 0), the likelihood of the
    observation, the weighing and the summary -> (belief, phase mean, its std, rate mean, end mass)."""
    if dt_s > 0.0:
        belief = _forward(
            belief, dt_s, rate, cell_s, rate_walk_cells2_per_s, phase_walk_cells2_per_s, jump_per_s, target
        )
    log_l = _log_likelihood(point, information, mean, model_information, log_det_covariance, log_det_weight)
    return _weigh_and_summarise(belief, log_l, phase_s, rate, end_from)


@_compiled
def _predict(
    belief: FloatArray,
    dt_s: float,
    rate: FloatArray,
    cell_s: float,
    rate_walk_cells2_per_s: float,
    phase_walk_cells2_per_s: float,
    jump_per_s: float,
    target: FloatArray,
    phase_s: FloatArray,
    end_from: int,
) -> tuple[FloatArray, float, float, float, float]:
    """The transition over ``dt_s`` > 0 and the summary in one call."""
    moved = _forward(belief, dt_s, rate, cell_s, rate_walk_cells2_per_s, phase_walk_cells2_per_s, jump_per_s, target)
    phase, std, mean_rate, end = _summary(moved, phase_s, rate, end_from)
    return moved, phase, std, mean_rate, end


class PhaseFilter:
    """The live phase of a running repetition (causal; see the module docstring).

    One observation is one compiled call (:func:`_observe`: the transition, the likelihood, the weighing
    and the summary); the pieces are the module's :func:`transition`, :func:`log_likelihood` and the
    kernels they call.

    Parameters
    ----------
    model : the model and dynamics on the phase grid (:meth:`PhaseModel.from_model`).
    """

    def __init__(self, model: PhaseModel) -> None:
        self.model = model
        self.belief = model.initial_belief.copy()
        self.t_s = 0.0
        self._summary = PhaseEstimate(0.0, *_summary(self.belief, model.phase_s, model.rate, model.end_from))
        # The kernels' arguments that do not change (one observation is one call; this saves looking them up).
        self._dynamics = (
            model.rate,
            model.cell_s,
            model.rate_walk_cells2_per_s,
            model.phase_walk_cells2_per_s,
            model.rate_jump_per_s,
            model.jump_target,
        )
        self._cells = (
            model.mean_m,
            model.information_m2,
            model.log_det_covariance,
            model.log_det_weight,
            model.phase_s,
            model.end_from,
        )

    def predict(self, t_s: float) -> None:
        """Move the belief to ``t_s`` (seconds since the start signal); earlier times are ignored."""
        if t_s > self.t_s:
            self.belief, phase, std, rate, end = _predict(
                self.belief, t_s - self.t_s, *self._dynamics, self.model.phase_s, self.model.end_from
            )
            self.t_s = t_s
            self._summary = PhaseEstimate(t_s, phase, std, rate, end)

    def observe(self, t_s: float, point: FloatArray, information: FloatArray) -> PhaseEstimate:
        """Weigh the belief at ``t_s`` by an observation: (3,) point and its (3, 3) information."""
        step = t_s - self.t_s
        self.belief, phase, std, rate, end = _observe(
            self.belief,
            step if step > 0.0 else 0.0,
            *self._dynamics,
            np.asarray(point, dtype=float),
            np.asarray(information, dtype=float),
            *self._cells,
        )
        if step > 0.0:
            self.t_s = t_s
        self._summary = PhaseEstimate(self.t_s, phase, std, rate, end)
        return self._summary

    def estimate(self) -> PhaseEstimate:
        """The summary of the current belief (computed once per change of the belief)."""
        return self._summary

    def phase_at(self, t_s: float) -> float:
        """The phase extrapolated to ``t_s`` at the estimated rate, in ``[0, T]`` (the belief is unchanged)."""
        estimate = self._summary
        phase = estimate.phase_s + estimate.rate * max(t_s - self.t_s, 0.0)
        return min(max(phase, 0.0), self.model.duration_s)


@dataclass(frozen=True)
class SmoothedPhase:
    """The phase of every observation of a finished repetition given all of them, and the model there.

    Attributes
    ----------
    phase_s : (K,) posterior mean phase (reference seconds, >= 0), made non-decreasing (a person does not
        go back along the path).
    prior_mean_m : (K, 3) the model's mean over the phase posterior, ``sum_c w_c x1(c)``.
    prior_covariance_m2 : (K, 3, 3) its covariance: the model's ``Q`` at the cells (``covariance_m2``
        without the floor) averaged over the posterior plus the spread of ``x1`` over it, so an uncertain
        phase widens the prior along the path (moment matching of the mixture).
    """

    phase_s: FloatArray
    prior_mean_m: FloatArray
    prior_covariance_m2: FloatArray


def smooth_phase(model: PhaseModel, t_s: FloatArray, points: FloatArray, information: FloatArray) -> SmoothedPhase:
    """The phase of every observation of a finished repetition, given all of them (forward-backward).

    Parameters
    ----------
    t_s : (K,) non-decreasing observation times since the start signal, >= 0.
    points : (K, 3) observed positions.
    information : (K, 3, 3) their information matrices.
    """
    t_s = np.asarray(t_s, dtype=float)
    if t_s.size == 0:
        return SmoothedPhase(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    if np.any(np.diff(t_s) < 0.0) or t_s[0] < 0.0:
        raise ValueError("observation times must be >= 0 and non-decreasing")
    steps = np.diff(t_s, prepend=0.0)
    beliefs, likelihoods = [], []
    belief = model.initial_belief
    for k in range(t_s.size):
        belief, likelihood = _weigh(
            transition(belief, model, steps[k]), log_likelihood(model, points[k], information[k])
        )
        beliefs.append(belief)
        likelihoods.append(likelihood)
    weights = np.empty((t_s.size, model.phase_s.size))
    backward = np.ones_like(belief)
    for k in range(t_s.size - 1, -1, -1):
        posterior = beliefs[k] * backward
        weights[k] = posterior.sum(axis=0) / posterior.sum()
        backward = transition(likelihoods[k][None, :] * backward, model, steps[k], adjoint=True)
        backward /= backward.max()
    mean = weights @ model.mean_m
    spread = model.mean_m[None, :, :] - mean[:, None, :]
    covariance = (
        np.einsum("kc,cij->kij", weights, model.covariance_m2)
        - model.floor_m2 * np.eye(3)
        + np.einsum("kc,kci,kcj->kij", weights, spread, spread)
    )
    return SmoothedPhase(np.maximum.accumulate(weights @ np.maximum(model.phase_s, 0.0)), mean, covariance)
