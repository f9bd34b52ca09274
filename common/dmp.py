"""Dynamic Movement Primitives (DMP), dimension-generic and loop-free.

Per axis (Ijspeert et al. 2013 family, SPEC section 2)::

    tau y' = z
    tau z' = alpha (beta (g - y) - z) + s(t) * scale * f(x),   f(x) = sum_i w_i psi_i(x) / sum_i psi_i(x)

with ``tau = T`` (the duration), Gaussian kernels ``psi_i(x) = exp(-h_i (x - c_i)^2)``
whose centres are uniform in *time* over ``[0, T]``, a phase ``x(t)`` that is
either linear (``x = t / T`` clipped to ``[0, 1]``) or exponential
(``x = exp(-alpha_x t / T)``), and a gate ``s(t)`` that switches the forcing off
with a 5th-order smoothstep over the last ``gate_width * T`` before ``T``
(``s = 0`` for ``t >= T``, so every rollout converges to ``g``).

Forcing scale. The reference multiplies ``f`` by ``g - y0``; on a curve that ends
where it starts (``g ~ y0`` on an axis) the fitted weights are divided by that
near-zero number and blow up, and any change of start or goal then multiplies
the forcing by a meaningless ratio. The default here is ``scaling="none"``
(``scale = 1``): the system is then linear in ``(y0, g, f)``, so moving start
and goal by the same offset translates the trajectory exactly. ``"goal"`` keeps
the reference behaviour for goal-directed generalisation, but an axis with
``|g - y0| < goal_threshold_m`` uses ``scale = 1`` instead.

Everything is vectorised over samples, kernels and axes: training is one
regularised least-squares solve with ``D`` right-hand sides, and the rollout is
the exact first-order-hold discretisation of the 2-state linear system (the
phase and gate are known functions of time, so the forcing is a known input),
filtered with :func:`scipy.signal.lfilter` for all axes at once.

Units: SI (seconds, metres); arrays are ``float64``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg
import scipy.linalg.blas
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.interpolate import CubicHermiteSpline
from scipy.signal import lfilter, savgol_filter

FloatArray = NDArray[np.float64]

RECORD_SCHEMA = "laif.dmp"
# Version 1 named the goal threshold "goal_threshold"; it still loads.
RECORD_VERSION = 2

# Logits of the normalised kernels are clamped at this value before exp():
# exp(-50) ~ 2e-22 is far below float64 resolution next to the dominant kernel
# (>= exp(-1)), and the clamp keeps exp() and the Gram matrix products out of
# the subnormal range, which is an order of magnitude slower.
_LOGIT_FLOOR = -50.0
# Internal rollout step is at most kernel spacing / this (2 ms for T = 8 s, M = 100).
_STEPS_PER_KERNEL = 40
# Relative tolerance under which sample times count as uniform.
_UNIFORM_RTOL = 1e-6


class DMPConfig(BaseModel):
    """Options of a DMP (the SPEC's symbols in the descriptions), validated on construction.

    The services embed it as their ``dmp`` section; a stored model record carries it.

    Attributes
    ----------
    alpha : float
        Damping gain ``a`` (> 0), default 20.
    beta : float
        Spring ratio ``b`` (> 0), default 0.8; ``beta = alpha / 4`` is critical damping.
    n_kernels : int
        Number of Gaussian kernels ``M`` (>= 2), default 100.
    phase : {"linear", "exponential"}
        Canonical system: ``x = t/T`` clipped to [0, 1], or ``x = exp(-alpha_x t/T)``.
    alpha_x : float
        Decay ``a_x`` of the exponential phase (> 0); ignored for the linear phase.
    gate_width : float
        Width of the smoothstep that switches the forcing off before ``T``, as a
        fraction of ``T``, in (0, 1].
    scaling : {"none", "goal"}
        Forcing scale: 1, or ``g - y0`` per axis (guarded, see the module docstring).
    goal_threshold_m : float
        With ``scaling="goal"``, axes with ``|g - y0|`` below this use scale 1.
    objective : {"forcing", "position"}
        Training target. ``"forcing"`` (SPEC/reference): regress the forcing
        term computed from numerical derivatives. ``"position"``: regress the
        positions themselves on the system's responses to the gated kernels,
        i.e. minimise the rollout error directly; no derivatives, far less
        sensitive to noisy demonstrations (needs uniform sampling).
    derivative : {"savgol", "gradient"}
        Derivatives for ``objective="forcing"``: Savitzky-Golay (cubic, needs
        uniform sampling, demonstration mirrored about its end samples, i.e.
        taken at rest beyond its ends) or second-order finite differences
        :func:`numpy.gradient` (any sampling, one-sided at the ends, where noise
        is amplified most).
    savgol_window : int
        Odd Savitzky-Golay window length in samples (>= 5).
    ridge : float
        Tikhonov term of the normal equations, relative to the mean diagonal of
        the Gram matrix (> 0).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    alpha: float = Field(default=20.0, gt=0)
    beta: float = Field(default=0.8, gt=0)
    n_kernels: int = Field(default=100, ge=2)
    phase: Literal["linear", "exponential"] = "linear"
    alpha_x: float = Field(default=4.6, gt=0)
    gate_width: float = Field(default=0.05, gt=0, le=1)
    scaling: Literal["none", "goal"] = "none"
    goal_threshold_m: float = Field(default=1e-2, gt=0)
    objective: Literal["forcing", "position"] = "forcing"
    derivative: Literal["savgol", "gradient"] = "savgol"
    savgol_window: int = Field(default=21, ge=5)
    ridge: float = Field(default=1e-10, gt=0)

    @field_validator("savgol_window")
    @classmethod
    def _odd_window(cls, window: int) -> int:
        if window % 2 == 0:
            raise ValueError(f"savgol_window must be odd, got {window!r}")
        return window


# ---------------------------------------------------------------------------
# Pure functions
# ---------------------------------------------------------------------------


def phase(t: ArrayLike, duration: float, config: DMPConfig) -> FloatArray:
    """Canonical phase ``x(t)``.

    Parameters
    ----------
    t : (N,) array
        Times since the start of the motion (s).
    duration : float
        Motion duration ``T`` (s).
    config : DMPConfig

    Returns
    -------
    (N,) array
        ``clip(t/T, 0, 1)`` (linear) or ``exp(-alpha_x max(t, 0)/T)`` (exponential).
    """
    s = np.asarray(t, dtype=float) / duration
    if config.phase == "linear":
        return np.clip(s, 0.0, 1.0)
    return np.exp(-config.alpha_x * np.maximum(s, 0.0))


def smoothstep5(u: ArrayLike) -> FloatArray:
    """The quintic smoothstep ``10 u^3 - 15 u^4 + 6 u^5`` of ``u`` clipped to [0, 1] (zero 1st and 2nd derivatives at both ends)."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    return u**3 * (10.0 + u * (6.0 * u - 15.0))


def gate(t: ArrayLike, duration: float, config: DMPConfig) -> FloatArray:
    """Forcing gate ``s(t)``: 1, then a 5th-order smoothstep down to 0 over ``[(1 - w) T, T]``.

    Parameters
    ----------
    t : (N,) array
        Times since the start of the motion (s).
    duration : float
        ``T`` (s).
    config : DMPConfig
        ``gate_width`` is ``w``.

    Returns
    -------
    (N,) array in [0, 1]; exactly 0 for ``t >= T``.
    """
    w = config.gate_width
    return 1.0 - smoothstep5((np.asarray(t, dtype=float) / duration - (1.0 - w)) / w)


def kernels(config: DMPConfig) -> tuple[FloatArray, FloatArray]:
    """Kernel centres and widths in phase space.

    Returns
    -------
    centres : (M,) array
        Uniform in time over [0, T]: ``linspace(0, 1, M)`` (linear phase) or
        ``exp(-alpha_x linspace(0, 1, M))`` (exponential phase, decreasing).
    widths : (M,) array
        ``h_i = 1 / dc_i^2`` with ``dc_i`` the spacing to the next centre (the last
        kernel reuses its neighbour's spacing).
    """
    s = np.linspace(0.0, 1.0, config.n_kernels)
    centres = s if config.phase == "linear" else np.exp(-config.alpha_x * s)
    spacing = np.abs(np.diff(centres))
    return centres, 1.0 / np.append(spacing, spacing[-1]) ** 2


def basis(x: ArrayLike, config: DMPConfig, row_scale: ArrayLike | None = None) -> FloatArray:
    """Normalised kernel activations ``psi_i(x) / sum_j psi_j(x)``, optionally row-scaled.

    ``x`` is clipped to the span of the centres (this only matters for the
    exponential phase after ``T``, where the gate is 0 anyway), so the sum never
    underflows.

    Parameters
    ----------
    x : (N,) array
        Phase values.
    config : DMPConfig
    row_scale : (N,) array, optional
        Multiplies each row (with the gate this is the design matrix).

    Returns
    -------
    (N, M) array
        Non-negative rows summing to 1 (to ``row_scale`` if given).
    """
    centres, widths = kernels(config)
    xc = np.clip(np.asarray(x, dtype=float), centres.min(), centres.max())
    act = np.subtract.outer(xc, centres)
    np.square(act, out=act)
    act *= -widths
    np.maximum(act, _LOGIT_FLOOR, out=act)
    np.exp(act, out=act)
    norm = 1.0 / act.sum(axis=1)
    if row_scale is not None:
        norm *= np.asarray(row_scale, dtype=float)
    act *= norm[:, None]
    return act


def forcing_scale(y0: ArrayLike, goal: ArrayLike, config: DMPConfig) -> FloatArray:
    """Per-axis forcing scale, (D,) start and goal -> (D,).

    1 for ``scaling="none"``; ``g - y0`` for ``scaling="goal"``, except 1 on axes
    where ``|g - y0| < goal_threshold_m`` (no division by a near-zero number).
    """
    delta = np.asarray(goal, dtype=float) - np.asarray(y0, dtype=float)
    if config.scaling == "none":
        return np.ones_like(delta)
    return np.where(np.abs(delta) < config.goal_threshold_m, 1.0, delta)


def derivatives(t: FloatArray, Y: FloatArray, config: DMPConfig) -> tuple[FloatArray, FloatArray]:
    """Velocities and accelerations of sampled positions (``config.derivative``).

    Parameters
    ----------
    t : (N,) array
        Strictly increasing times (s); uniform if ``config.derivative == "savgol"``.
    Y : (N, D) array
        Positions.
    config : DMPConfig

    Returns
    -------
    Yd, Ydd : (N, D) arrays
    """
    if config.derivative == "gradient":
        Yd = np.gradient(Y, t, axis=0, edge_order=2)
        return Yd, np.gradient(Yd, t, axis=0, edge_order=2)
    dt = _uniform_step(t, "DMPConfig.derivative='savgol'")
    if len(t) < config.savgol_window:
        raise ValueError(f"Y has {len(t)} samples, fewer than DMPConfig.savgol_window={config.savgol_window}")
    window = config.savgol_window
    return (
        savgol_filter(Y, window, 3, deriv=1, delta=dt, axis=0, mode="mirror"),
        savgol_filter(Y, window, 3, deriv=2, delta=dt, axis=0, mode="mirror"),
    )


def fit_weights(t: ArrayLike, Y: ArrayLike, config: DMPConfig) -> FloatArray:
    """Least-squares DMP weights of a demonstration.

    ``y0 = Y[0]``, ``g = Y[-1]``, ``T = tau = t[-1] - t[0]``. The design matrix is
    ``Phi[n, i] = s(t_n) psi_i(x_n) / sum_j psi_j(x_n)`` (gate inside the design,
    never divided by). ``objective="forcing"`` regresses the target forcing
    ``F = T^2 y'' - alpha (beta (g - y) - T y')`` on ``Phi``; ``"position"``
    regresses ``Y`` minus the unforced response from ``y0`` (at rest) on the
    responses of the linear system to the columns of ``Phi``. Either way one
    Cholesky solve of the ridge-regularised normal equations serves all axes;
    the per-axis forcing scale divides the solution.

    Parameters
    ----------
    t : (N,) array
        Strictly increasing sample times (s), any origin.
    Y : (N, D) array
        Demonstrated positions.
    config : DMPConfig

    Returns
    -------
    (D, M) array
        Weights ``W``.
    """
    t, Y = _check_samples(t, Y)
    tr = t - t[0]
    T = float(tr[-1])
    c = config
    design = basis(phase(tr, T, c), c, gate(tr, T, c))
    if c.objective == "forcing":
        Yd, Ydd = derivatives(tr, Y, c)
        target = T**2 * Ydd - c.alpha * (c.beta * (Y[-1] - Y) - T * Yd)
    else:
        dt = _uniform_step(tr, "DMPConfig.objective='position'")
        zeros = np.zeros(design.shape[1])
        design = rollout_linear_system(design, dt, zeros, zeros, zeros, c.alpha, c.beta, T)[0]
        free = rollout_linear_system(np.zeros_like(Y), dt, Y[0], Y[-1], np.zeros(Y.shape[1]), c.alpha, c.beta, T)[0]
        target = Y - free
    # Upper triangle of design^T design (design.T is Fortran-ordered: no copy).
    gram = scipy.linalg.blas.dsyrk(1.0, design.T)
    gram[np.diag_indices_from(gram)] += c.ridge * np.trace(gram) / gram.shape[0]
    weights = scipy.linalg.cho_solve(
        scipy.linalg.cho_factor(gram, lower=False, check_finite=False), design.T @ target, check_finite=False
    )
    return (weights / forcing_scale(Y[0], Y[-1], c)).T


def rollout_linear_system(
    u: ArrayLike,
    dt: float,
    y0: ArrayLike,
    goal: ArrayLike,
    v0: ArrayLike,
    alpha: float,
    beta: float,
    tau: float,
) -> tuple[FloatArray, FloatArray]:
    """Response of ``tau y' = z, tau z' = alpha (beta (g - y) - z) + u`` to a sampled input.

    The input is taken piecewise linear between samples (first-order hold); for
    such an input the discretisation is exact. With ``e = y - g`` the state
    ``x = [e, z]`` obeys ``x[k] = Phi x[k-1] + G0 u[k-1] + G1 u[k]``, where ``Phi``,
    ``G0``, ``G1`` come from one 4x4 matrix exponential (any damping, including
    the repeated eigenvalue at ``beta = alpha / 4``). Since
    ``(I - Phi q^-1)^-1 = (I - adj(Phi) q^-1) / det(I - Phi q^-1)`` for 2x2 matrices,
    each state is a 2nd-order IIR filter of ``u``; the initial state enters
    through the filter's initial conditions. One :func:`scipy.signal.lfilter`
    call per state serves all axes.

    Parameters
    ----------
    u : (N, D) array
        Input at times ``k * dt``, ``k = 0..N-1``.
    dt : float
        Sample spacing (s).
    y0, goal, v0 : (D,) arrays
        Initial position, goal and initial velocity ``y'(0)``.
    alpha, beta, tau : float
        System constants.

    Returns
    -------
    Y, Yd : (N, D) arrays
        Positions and velocities ``y' = z / tau`` at the sample times.
    """
    u = np.asarray(u, dtype=float)
    goal = np.asarray(goal, dtype=float)
    aug = np.zeros((4, 4))
    aug[:2, :2] = np.array([[0.0, 1.0], [-alpha * beta, -alpha]]) / tau
    aug[1, 2] = 1.0 / tau
    aug[2, 3] = 1.0
    expo = scipy.linalg.expm(aug * dt)
    Phi, gamma_u, gamma_slope = expo[:2, :2], expo[:2, 2], expo[:2, 3] / dt
    g0, g1 = gamma_u - gamma_slope, gamma_slope
    adj = np.array([[Phi[1, 1], -Phi[0, 1]], [-Phi[1, 0], Phi[0, 0]]])
    numerators = np.stack([g1, g0 - adj @ g1, -adj @ g0])  # (3 taps, 2 states)
    denominator = [1.0, -np.trace(Phi), np.linalg.det(Phi)]
    # x[0] = x0 instead of the filter's G1 u[0]; the difference d is a free response.
    d = np.stack([np.asarray(y0, dtype=float) - goal, tau * np.asarray(v0, dtype=float)]) - np.outer(g1, u[0])
    zi = np.stack([d, -adj @ d], axis=1)  # (2 states, 2 delays, D)
    e, z = (lfilter(numerators[:, r], denominator, u, axis=0, zi=zi[r])[0] for r in range(2))
    return e + goal, z / tau


# ---------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DMP:
    """A trained (or linear) DMP; immutable, arrays are read-only copies.

    Attributes
    ----------
    config : DMPConfig
    y0 : (D,) array
        Start position of the demonstration.
    goal : (D,) array
        Goal position ``g``.
    duration : float
        ``T = tau`` (s).
    weights : (D, M) array
        Kernel weights, ``M = config.n_kernels``.
    """

    config: DMPConfig
    y0: FloatArray
    goal: FloatArray
    duration: float
    weights: FloatArray

    def __post_init__(self) -> None:
        y0 = _read_only(self.y0, "y0")
        goal = _read_only(self.goal, "goal")
        weights = _read_only(self.weights, "weights")
        if y0.ndim != 1 or y0.size == 0:
            raise ValueError(f"y0 must have shape (D,), got {y0.shape}")
        if goal.shape != y0.shape:
            raise ValueError(f"goal must have shape {y0.shape}, got {goal.shape}")
        if weights.shape != (y0.size, self.config.n_kernels):
            raise ValueError(f"weights must have shape {(y0.size, self.config.n_kernels)}, got {weights.shape}")
        duration = self.duration
        if isinstance(duration, bool) or not isinstance(duration, (int, float, np.floating)):
            raise ValueError(f"duration must be a real number, got {duration!r}")
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"duration must be finite and > 0, got {duration!r}")
        object.__setattr__(self, "y0", y0)
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "duration", float(duration))

    @property
    def dim(self) -> int:
        """Number of axes ``D``."""
        return self.y0.size

    @classmethod
    def fit(cls, t: ArrayLike, Y: ArrayLike, config: DMPConfig | None = None) -> DMP:
        """Train on a demonstration: ``t`` (N,) strictly increasing, ``Y`` (N, D). See :func:`fit_weights`."""
        config = DMPConfig() if config is None else config
        t, Y = _check_samples(t, Y)
        return cls(config, Y[0], Y[-1], float(t[-1] - t[0]), fit_weights(t, Y, config))

    @classmethod
    def linear(cls, y0: ArrayLike, goal: ArrayLike, duration: float, config: DMPConfig | None = None) -> DMP:
        """The model-free prediction of repetition 1: zero weights, only the spring-damper.

        ``y0`` and ``goal`` are (D,); the rollout goes from rest at ``y0`` to ``goal``.
        """
        config = DMPConfig() if config is None else config
        y0 = np.asarray(y0, dtype=float)
        return cls(config, y0, goal, duration, np.zeros((y0.size, config.n_kernels)))

    def rollout(
        self,
        t: ArrayLike,
        *,
        y0: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        v0: ArrayLike | None = None,
    ) -> FloatArray:
        """Positions (N, D) at times ``t`` (N,); see :meth:`rollout_with_velocity`."""
        return self.rollout_with_velocity(t, y0=y0, goal=goal, v0=v0)[0]

    def rollout_with_velocity(
        self,
        t: ArrayLike,
        *,
        y0: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        v0: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Integrate the DMP from rest (or ``v0``) at ``t = 0``.

        Parameters
        ----------
        t : (N,) array
            Strictly increasing times ``>= 0`` since the start of the motion; may
            extend past ``T`` (the forcing is 0 there and the output tends to ``g``).
            Uniform times from 0 with a step of at most ``T / (40 (M - 1))`` are
            used directly; other times are served by a rollout on such a grid
            and cubic Hermite interpolation (position and velocity).
        y0, goal : (D,) arrays, optional
            Start and goal; default the trained ones. With ``scaling="goal"`` the
            forcing scale follows them.
        v0 : (D,) array, optional
            Initial velocity, default 0.

        Returns
        -------
        Y, Yd : (N, D) arrays
            Positions and velocities.
        """
        t = np.asarray(t, dtype=float)
        if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)):
            raise ValueError("t must be a non-empty finite 1-D array")
        if np.any(np.diff(t) <= 0.0) or t[0] < 0.0:
            raise ValueError("t must be strictly increasing and >= 0")
        y0 = self.y0 if y0 is None else self._axis_vector(y0, "y0")
        goal = self.goal if goal is None else self._axis_vector(goal, "goal")
        v0 = np.zeros(self.dim) if v0 is None else self._axis_vector(v0, "v0")

        c, T = self.config, self.duration
        max_step = T / (_STEPS_PER_KERNEL * (c.n_kernels - 1))
        step = t[-1] / (t.size - 1) if t.size > 1 else max_step
        direct = t[0] <= _UNIFORM_RTOL * step and step <= max_step and _is_uniform(t)
        if direct:
            grid = t
        else:
            n = math.ceil(t[-1] / max_step)
            grid, step = np.linspace(0.0, t[-1], n + 1), t[-1] / n

        forced = grid[: np.searchsorted(grid, T)]  # the gate is 0 from T on
        u = np.zeros((grid.size, self.dim))
        # einsum, not BLAS: a threaded gemm here leaves spinning worker threads
        # that slow the rest of the rollout ~3x on a busy 2-core machine.
        scaled = self.weights * forcing_scale(y0, goal, c)[:, None]
        u[: forced.size] = np.einsum("nm,dm->nd", basis(phase(forced, T, c), c), scaled)
        u[: forced.size] *= gate(forced, T, c)[:, None]
        Y, Yd = rollout_linear_system(u, step, y0, goal, v0, c.alpha, c.beta, T)
        if direct:
            return Y, Yd
        spline = CubicHermiteSpline(grid, Y, Yd, axis=0)
        return spline(t), spline(t, 1)

    def residual(self, t: ArrayLike, Y: ArrayLike) -> FloatArray:
        """Rollout at ``t - t[0]`` minus ``Y``: ``t`` (N,), ``Y`` (N, D) -> (N, D)."""
        t, Y = _check_samples(t, Y)
        if Y.shape[1] != self.dim:
            raise ValueError(f"Y must have {self.dim} columns, got {Y.shape[1]}")
        return self.rollout(t - t[0]) - Y

    def to_record(self) -> dict[str, Any]:
        """JSON-serialisable, versioned record; floats round-trip bit-exactly through :mod:`json`."""
        return {
            "schema": RECORD_SCHEMA,
            "version": RECORD_VERSION,
            "config": self.config.model_dump(),
            "y0": self.y0.tolist(),
            "goal": self.goal.tolist(),
            "duration": self.duration,
            "weights": self.weights.tolist(),
        }

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> DMP:
        """Rebuild a DMP from :meth:`to_record` output, validating every field.

        Raises
        ------
        ValueError
            Naming the offending field (schema, version, config, y0, goal,
            duration, weights): wrong type, shape, version or a non-finite number.
        """
        if not isinstance(record, Mapping):
            raise ValueError(f"record must be a mapping, got {type(record).__name__}")
        expected = {"schema", "version", "config", "y0", "goal", "duration", "weights"}
        if set(record) != expected:
            raise ValueError(f"record fields must be {sorted(expected)}, got {sorted(record)}")
        if record["schema"] != RECORD_SCHEMA:
            raise ValueError(f"schema must be {RECORD_SCHEMA!r}, got {record['schema']!r}")
        version = record["version"]
        if type(version) is not int or version not in (1, RECORD_VERSION):
            raise ValueError(f"version must be 1 or {RECORD_VERSION}, got {version!r}")
        fields = set(DMPConfig.model_fields)
        options = record["config"]
        if isinstance(options, Mapping) and version == 1:
            options = {
                "goal_threshold_m" if name == "goal_threshold" else name: value for name, value in options.items()
            }
        if not isinstance(options, Mapping) or set(options) != fields:
            raise ValueError(f"config must be a mapping with fields {sorted(fields)}")
        # Strict: a record holds JSON numbers, never strings to be coerced.
        config = DMPConfig.model_validate(options, strict=True)
        y0, goal, weights, duration = (
            _finite_array(record[name], name, ndim)
            for name, ndim in (("y0", 1), ("goal", 1), ("weights", 2), ("duration", 0))
        )
        return cls(config, y0, goal, float(duration), weights)

    def _axis_vector(self, value: ArrayLike, name: str) -> FloatArray:
        vec = np.asarray(value, dtype=float)
        if vec.shape != (self.dim,):
            raise ValueError(f"{name} must have shape ({self.dim},), got {vec.shape}")
        return vec


def fit_residual(t: ArrayLike, Y: ArrayLike, config: DMPConfig | None = None) -> tuple[DMP, FloatArray]:
    """Train a DMP and return it with its training residual (rollout minus ``Y``, (N, D)).

    The residual is what the fusion module turns into the model covariance
    ``Q_fit`` (SPEC section 2, "Modelling covariance").
    """
    model = DMP.fit(t, Y, config)
    return model, model.residual(t, Y)


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def _uniform_step(t: FloatArray, user: str) -> float:
    if not _is_uniform(t):
        raise ValueError(f"{user} needs uniformly sampled t; resample the data first")
    return float((t[-1] - t[0]) / (t.size - 1))


def _is_uniform(t: FloatArray) -> bool:
    if t.size < 3:
        return True
    dt = np.diff(t)
    mean = (t[-1] - t[0]) / (t.size - 1)
    return bool(np.max(np.abs(dt - mean)) <= _UNIFORM_RTOL * mean)


def _check_samples(t: ArrayLike, Y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    t = np.asarray(t, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if t.ndim != 1 or t.size < 3:
        raise ValueError(f"t must have shape (N,) with N >= 3, got {t.shape}")
    if Y.ndim != 2 or Y.shape[0] != t.size or Y.shape[1] == 0:
        raise ValueError(f"Y must have shape ({t.size}, D), got {Y.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(Y))):
        raise ValueError("t and Y must be finite")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("t must be strictly increasing")
    return t, Y


def _read_only(value: ArrayLike, name: str) -> FloatArray:
    arr = np.array(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


def _finite_array(value: Any, name: str, ndim: int) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric with {ndim} dimension(s): {exc}") from None
    if isinstance(value, (bool, str)) or arr.ndim != ndim:
        raise ValueError(f"{name} must be numeric with {ndim} dimension(s), got {value!r:.80}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must contain only finite numbers")
    return arr
