"""The simulated demonstrator: a person who never repeats a motion at the same pace.

Each repetition of :class:`HumanSettings` ``kind = "variable"`` draws, from a
seeded generator,

- a pace factor ``c`` (1.3 is 30 % faster) and a start delay ``d`` (negative:
  the person starts before the operator's start signal);
- a smooth monotone time warp ``g`` of the normalised progress ``u``::

      u(t) = clip((t - d) c / T, 0, 1),
      g(u) = u + w sum_j b_j sin(pi j u) / (pi j),   sum_j |b_j| = 1,  0 <= w < 1,

  so ``g(0) = 0``, ``g(1) = 1`` and ``g'(u) >= 1 - w > 0``: the person hesitates
  and hurries but never goes back;
- a spatial variation of a few millimetres on the table plane, smooth along the
  path (``a_0 + sum_j a_j sin(pi j g)`` per axis), so the goal moves too;
- a tremor: a sinusoid at ``tremor_frequency_hz`` with a random phase per axis.

The fingertip is at ``path(g(u(t)) T)`` plus the variation and the tremor. The
*reference time* ``tau(t) = g(u(t)) T`` is the ground truth of the phase map
that the alignment estimates. ``kind = "same"`` is the paper's demonstrator
(``c = 1``, ``d = 0``, nothing else), and ``kind = "playback"`` replays recorded
demonstrations (:func:`load_demonstrations`).
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from laif.common.errors import SettingsError
from laif.common.geometry import FloatArray
from laif.common.scene import TablePath

HumanKind = Literal["same", "variable", "playback"]


class HumanSettings(BaseModel):
    """How the simulated person repeats the motion (defaults: ``same``, the paper's demonstrator).

    The ``*_min``/``*_max`` pairs are the uniform ranges each repetition draws from.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: HumanKind = "same"
    pace_min: float = Field(default=0.7, gt=0, description="Slowest pace factor (0.7: 30 % slower).")
    pace_max: float = Field(default=1.3, gt=0)
    start_delay_min_s: float = Field(default=-0.3, description="Negative: starts before the start signal.")
    start_delay_max_s: float = 0.8
    warp_fraction: float = Field(
        default=0.3, ge=0, lt=1, description="Peak relative change of the pace inside a repetition (< 1: monotone)."
    )
    warp_harmonics: int = Field(default=3, ge=1)
    spatial_m: float = Field(default=0.003, ge=0, description="Std of the path's offset on the table, per axis.")
    tremor_m: float = Field(default=0.0005, ge=0, description="Tremor amplitude per axis.")
    tremor_frequency_hz: float = Field(default=9.0, gt=0)
    playback_file: Path | None = Field(
        default=None,
        description="kind = playback: CSV or NPY of t_s, x_m, y_m, z_m in the table frame; a "
        "repetition column (or t restarting from 0) splits it into repetitions.",
    )
    first_repetition_same: bool = Field(
        default=True, description="Repetition 1 at the reference pace: the first model defines the phase."
    )

    @model_validator(mode="after")
    def _ranges(self) -> HumanSettings:
        if self.pace_max < self.pace_min:
            raise ValueError(f"pace_max = {self.pace_max} is below pace_min = {self.pace_min}")
        if self.start_delay_max_s < self.start_delay_min_s:
            raise ValueError(
                f"start_delay_max_s = {self.start_delay_max_s} is below start_delay_min_s = {self.start_delay_min_s}"
            )
        if self.kind == "playback" and self.playback_file is None:
            raise ValueError("kind = 'playback' needs playback_file")
        return self


class Demonstrator(Protocol):
    """One repetition of a demonstration: where the fingertip is, ``t`` seconds after the start signal."""

    @property
    def duration_s(self) -> float:
        """Time from the start signal to the end of the motion."""

    def position(self, t: FloatArray) -> FloatArray:
        """(N,) times -> (N, 3) fingertip positions, metres; at rest before the start and after the end."""

    def reference_time(self, t: FloatArray) -> FloatArray:
        """(N,) times -> (N,) the true phase (reference time) where it is known, else the time itself."""


@dataclass(frozen=True)
class VariedDemonstration:
    """One repetition of the path by the variable person (see the module docstring for the symbols).

    Attributes
    ----------
    path : the reference stroke (its ``duration_s`` is ``T``).
    pace : ``c``.
    start_delay_s : ``d``.
    warp_fraction : ``w``.
    warp_coefficients : (J,) ``b_j``, ``sum |b_j| = 1`` (or all zero).
    offset_coefficients_m : (J + 1, 3) ``a_0 .. a_J`` (z column zero: the finger stays on the table).
    tremor_m, tremor_frequency_hz : amplitude and frequency of the tremor.
    tremor_phase_rad : (3,) phase per axis.
    """

    path: TablePath
    pace: float = 1.0
    start_delay_s: float = 0.0
    warp_fraction: float = 0.0
    warp_coefficients: FloatArray = field(default_factory=lambda: np.zeros(1))
    offset_coefficients_m: FloatArray = field(default_factory=lambda: np.zeros((1, 3)))
    tremor_m: float = 0.0
    tremor_frequency_hz: float = 9.0
    tremor_phase_rad: FloatArray = field(default_factory=lambda: np.zeros(3))

    @property
    def duration_s(self) -> float:
        return self.start_delay_s + self.path.duration_s / self.pace

    def progress(self, t: FloatArray) -> FloatArray:
        """(N,) times since the start signal -> (N,) warped progress ``g(u(t))`` in [0, 1]."""
        u = np.clip((np.asarray(t, dtype=float) - self.start_delay_s) * self.pace / self.path.duration_s, 0.0, 1.0)
        if self.warp_fraction == 0.0:
            return u
        j = np.arange(1, self.warp_coefficients.size + 1)
        warp = np.sin(np.pi * j * u[..., None]) / (np.pi * j) @ self.warp_coefficients
        return u + self.warp_fraction * warp

    def reference_time(self, t: FloatArray) -> FloatArray:
        """(N,) times since the start signal -> (N,) reference times ``tau = g T`` (the true phase map)."""
        return self.progress(t) * self.path.duration_s

    def position(self, t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=float)
        s = self.progress(t)
        point = self.path.at_fraction(s)
        if self.offset_coefficients_m.any():
            j = np.arange(self.offset_coefficients_m.shape[0])
            shape = np.where(j == 0, 1.0, np.sin(np.pi * j * s[..., None]))
            point = point + shape @ self.offset_coefficients_m
        if self.tremor_m > 0.0:
            angle = 2.0 * np.pi * self.tremor_frequency_hz * t[..., None] + self.tremor_phase_rad
            point = point + self.tremor_m * np.sin(angle)
        return point


@dataclass(frozen=True)
class RecordedDemonstration:
    """A recorded repetition played back: linear interpolation of the samples, at rest beyond its ends.

    Attributes
    ----------
    t_s : (N,) increasing sample times since the start signal.
    position_m : (N, 3) fingertip positions, table frame.
    """

    t_s: FloatArray
    position_m: FloatArray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def reference_time(self, t: FloatArray) -> FloatArray:
        """A recording has no known phase: its own time, within the recording."""
        return np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)

    def position(self, t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.position_m[:, axis]) for axis in range(3)], axis=-1)


def warp_coefficients(harmonics: int, rng: np.random.Generator) -> FloatArray:
    """(harmonics,) random warp coefficients ``b_j`` with ``sum |b_j| = 1`` (so the warp stays monotone)."""
    b = rng.normal(size=harmonics)
    return b / np.sum(np.abs(b))


def varied_repetition(path: TablePath, settings: HumanSettings, rng: np.random.Generator) -> VariedDemonstration:
    """Draw one repetition of the variable person from ``rng``."""
    harmonics = settings.warp_harmonics
    b = warp_coefficients(harmonics, rng)
    offsets = rng.normal(scale=settings.spatial_m, size=(harmonics + 1, 3))
    offsets[:, 2] = 0.0
    return VariedDemonstration(
        path=path,
        pace=float(rng.uniform(settings.pace_min, settings.pace_max)),
        start_delay_s=float(rng.uniform(settings.start_delay_min_s, settings.start_delay_max_s)),
        warp_fraction=settings.warp_fraction,
        warp_coefficients=b,
        offset_coefficients_m=offsets,
        tremor_m=settings.tremor_m,
        tremor_frequency_hz=settings.tremor_frequency_hz,
        tremor_phase_rad=rng.uniform(0.0, 2.0 * np.pi, size=3),
    )


def demonstrations(
    path: TablePath, settings: HumanSettings, repetitions: int, rng: np.random.Generator
) -> list[Demonstrator]:
    """The ``repetitions`` demonstrations of one run, drawn from ``rng``.

    ``same``: the reference path every time. ``variable``: one draw per
    repetition (repetition 1 at the reference pace when
    ``first_repetition_same``). ``playback``: the file's repetitions in turn.
    """
    if settings.kind == "same":
        return [VariedDemonstration(path) for _ in range(repetitions)]
    if settings.kind == "playback":
        assert settings.playback_file is not None  # the settings' validator requires it
        recorded = load_demonstrations(settings.playback_file)
        return [recorded[i % len(recorded)] for i in range(repetitions)]
    drawn: list[Demonstrator] = [varied_repetition(path, settings, rng) for _ in range(repetitions)]
    if settings.first_repetition_same:
        drawn[0] = VariedDemonstration(path)
    return drawn


def scheduled_repetitions(
    path: TablePath, timing: Sequence[tuple[float, float]], warp_fraction: float, rng: np.random.Generator
) -> list[Demonstrator]:
    """Repetition 1 at the reference pace, then one per ``(pace, start delay s)`` of ``timing``, each
    with a time warp of ``warp_fraction`` and random coefficients."""
    people: list[Demonstrator] = [VariedDemonstration(path)]
    for pace, delay in timing:
        people.append(
            VariedDemonstration(
                path,
                pace=pace,
                start_delay_s=delay,
                warp_fraction=warp_fraction,
                warp_coefficients=warp_coefficients(3, rng),
            )
        )
    return people


def load_demonstrations(file: Path) -> list[RecordedDemonstration]:
    """Recorded repetitions from a CSV (header ``t_s,x_m,y_m,z_m[,repetition]``) or an NPY ((N, 4) or (N, 5)).

    Without a repetition column, a new repetition starts wherever ``t`` goes
    back. Each repetition's times are shifted to start at 0.

    Raises
    ------
    SettingsError
        Naming the file and what is wrong with it (setting ``human.playback_file``).
    """

    def bad(reason: str) -> SettingsError:
        return SettingsError(f"setting human.playback_file = {str(file)!r}: {reason}")

    try:
        if file.suffix.lower() == ".npy":
            table = np.load(file, allow_pickle=False).astype(float)
        else:
            with file.open(newline="", encoding="utf-8") as stream:
                rows = [row for row in csv.reader(stream) if row and not row[0].lstrip().startswith("#")]
            if rows and not _is_number(rows[0][0]):
                rows = rows[1:]
            table = np.array([[float(value) for value in row] for row in rows], dtype=float)
    except (OSError, ValueError) as error:
        raise bad(str(error)) from None
    if table.ndim != 2 or table.shape[1] not in (4, 5) or table.shape[0] < 2:
        raise bad(f"expected rows of t_s, x_m, y_m, z_m[, repetition], got an array of shape {table.shape}")
    if not np.isfinite(table).all():
        raise bad("it holds values that are not finite")
    if table.shape[1] == 5:
        starts = np.flatnonzero(np.diff(table[:, 4]) != 0) + 1
    else:
        starts = np.flatnonzero(np.diff(table[:, 0]) < 0) + 1
    repetitions = []
    for number, segment in enumerate(np.split(table, starts), start=1):
        t = segment[:, 0] - segment[0, 0]
        if segment.shape[0] < 2 or not np.all(np.diff(t) > 0):
            raise bad(f"repetition {number}: times must increase and hold at least 2 samples")
        repetitions.append(RecordedDemonstration(t, segment[:, 1:4].copy()))
    return repetitions


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
