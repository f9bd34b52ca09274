"""PNG figures of a demo run, like the paper's Fig. 3.

Per experiment (``<name>`` is the experiment):

* ``paths_<name>.png``: per repetition, the fused path (x-y) with the ground truth, the 1-sigma x-y
  marginals of S(P) (blue) and S(Q) (red) at evenly spaced ticks, the occluded observations (red
  crosses on the path) and the fruit (the occluder, a circle). Every ellipse is drawn: the axis limits
  are set from the path and the truth first, and a large ellipse is clipped to the axes (and noted in
  the panel when it is larger than the view) instead of being dropped.
* ``paths3d_<name>.png``: the fused paths of all repetitions in 3-D with the ground truth.
* ``det_P_<name>.png``: log10 det P(t) of every repetition on one axis (det P on the right-hand
  scale), over the reference time of the trained model, with the occluded stretch shaded.
* ``camera_<name>.png``: the camera's x-y path with its optical axis (arrows), its height, and the
  azimuth and elevation of the optical axis over time, per repetition.
* ``error_<name>.png`` (only with a ground truth, i.e. a simulated camera): the learned estimate's
  error over the reference time and the live estimate's error over time, occluded stretch shaded.
* ``summary_<name>.png``: one grid a reader of the paper recognises: the paths with their ellipses per
  repetition on top; det P(t), the 3-D paths, the camera and the error (or the camera's angles on a
  real cell) below.

They need matplotlib, the ``plots`` extra, which a robot PC's install may lack: without it
:class:`PlotsUnavailable` says so, and a run writes its results before it draws (the figures are the last
thing it writes).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from laif.common.errors import LaifError
from laif.common.geometry import FloatArray
from laif.demo.analysis import RepetitionLog, learned_estimate, occluded_window

#: The fruit's radius when ``occluder_m`` gives only its centre (laif.common.scene.Sphere's default).
OCCLUDER_RADIUS_M = 0.035
#: Ticks at which S(P) and S(Q) are drawn on a path.
ELLIPSE_TICKS = 7
P_COLOUR, Q_COLOUR, TRUTH_COLOUR, OCCLUDED_COLOUR = "tab:blue", "tab:red", "goldenrod", "red"


class PlotsUnavailable(LaifError):
    """matplotlib cannot be imported: no figures (the message names the extra that installs it)."""


def _pyplot():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # also a broken install (a dependency of matplotlib missing): the same cure
        raise PlotsUnavailable(
            f"no figures: matplotlib cannot be imported ({exc}); install the plots extra to "
            "draw them: pip install '.[plots]'"
        ) from None
    return plt


def ellipse_xy(centre: FloatArray, covariance: FloatArray, scale: float = 1.0, points: int = 60) -> FloatArray:
    """Outline (points, 2) of the x-y marginal of S(covariance) (1-sigma) around ``centre``."""
    values, vectors = np.linalg.eigh(covariance[:2, :2])
    angle = np.linspace(0.0, 2.0 * np.pi, points)
    circle = np.stack([np.cos(angle), np.sin(angle)])
    return (vectors @ (np.sqrt(np.maximum(values, 0.0))[:, None] * circle)).T * scale + centre[:2]


def ellipse_axes_xy(covariance: FloatArray, scale: float = 1.0) -> tuple[float, float, float]:
    """Full width, full height (m) and angle (deg) of the 1-sigma x-y marginal of S(covariance)."""
    values, vectors = np.linalg.eigh(np.asarray(covariance, dtype=float)[:2, :2])
    values = np.maximum(values, 0.0)
    major = vectors[:, 1]
    return (
        2.0 * scale * float(np.sqrt(values[1])),
        2.0 * scale * float(np.sqrt(values[0])),
        float(np.degrees(np.arctan2(major[1], major[0]))),
    )


# ----------------------------------------------------------------------------------------------- the data


def _seconds(log: RepetitionLog, stamps_ns: FloatArray) -> FloatArray:
    return (np.asarray(stamps_ns, dtype=float) - log.start_ns) / 1e9


def _live(log: RepetitionLog) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Stamps (n,) ns, positions (n, 3), P (n, 3, 3) and Q (n, 3, 3) of the live estimates, by tick."""
    stamps, _, estimate, P = log.estimate_arrays()
    Q = np.array([e.model_covariance_m2 for e in sorted(log.estimates, key=lambda e: e.tick)]).reshape(-1, 3, 3)
    return stamps, estimate.reshape(-1, 3), P.reshape(-1, 3, 3), Q


def _occluded_stamps(log: RepetitionLog) -> FloatArray:
    return np.array(sorted(o.stamp_ns for o in log.observations if o.occluded), dtype=float)


def _occluded_spans_s(log: RepetitionLog) -> list[tuple[float, float]]:
    """Runs of consecutive occluded observations, in seconds since the start of the repetition."""
    observations = sorted(log.observations, key=lambda o: o.stamp_ns)
    spans: list[tuple[float, float]] = []
    begin: int | None = None
    last = 0
    for observation in observations:
        if observation.occluded:
            begin = observation.stamp_ns if begin is None else begin
            last = observation.stamp_ns
        elif begin is not None:
            spans.append((begin, last))
            begin = None
    if begin is not None:
        spans.append((begin, last))
    return [((a - log.start_ns) / 1e9, (b - log.start_ns) / 1e9) for a, b in spans]


def _occluded_reference_window(log: RepetitionLog) -> tuple[float, float] | None:
    """The occluded stretch on the stroke (reference time, s): from the truth's phase when there is one,
    else from the live estimates' phase (or their clock time when fused on the clock)."""
    if log.truth:
        return occluded_window(log)
    stamps = _occluded_stamps(log)
    estimates = sorted(log.estimates, key=lambda e: e.stamp_ns)
    if not stamps.size or not estimates:
        return None
    t = np.array([e.stamp_ns for e in estimates], dtype=float)
    phase = np.array([e.t_s if e.phase_s is None else e.phase_s for e in estimates])
    at = np.interp(stamps, t, phase)
    return float(at.min()), float(at.max())


def _det_P_curve(log: RepetitionLog) -> tuple[FloatArray, FloatArray, str]:
    """Time (s), det P (m^6) and what the time is: the trained model's reference ticks, else the live ticks."""
    if log.record is not None:
        P = np.array(log.record.covariances_m2)
        return np.arange(P.shape[0]) * log.record.covariance_dt_s, np.linalg.det(P), "reference"
    stamps, _, P, _ = _live(log)
    return _seconds(log, stamps), np.linalg.det(P) if P.size else np.zeros(0), "clock"


def _optical_axes(log: RepetitionLog) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Camera positions (n, 3), optical axes (n, 3) (the camera's z axis) and times (n,) s."""
    positions, rotations = log.camera_path()
    states = [s for s in sorted(log.states, key=lambda s: s.stamp_ns) if log.start_ns <= s.stamp_ns <= log.stop_ns]
    times = _seconds(log, np.array([s.stamp_ns for s in states], dtype=float))
    axes = rotations[:, :, 2] if rotations.size else np.zeros((0, 3))
    return positions, axes, times


def _has_truth(log: RepetitionLog) -> bool:
    return bool(log.truth)


# --------------------------------------------------------------------------------------------- the panels


def _shade(
    axis: Any, spans: Sequence[tuple[float, float]], colour: str = OCCLUDED_COLOUR, label: str | None = "occluded"
) -> None:
    for index, (begin, end) in enumerate(spans):
        axis.axvspan(begin, max(end, begin + 1e-3), color=colour, alpha=0.12, lw=0, label=label if index == 0 else None)


def _square_limits(axis: Any, points: FloatArray, margin: float = 0.12) -> None:
    """Equal, square x-y limits around ``points`` (n, 2), from the data only (no ellipse moves them)."""
    points = points[np.all(np.isfinite(points), axis=1)]
    if not points.size:
        return
    low, high = points.min(axis=0), points.max(axis=0)
    centre = (low + high) / 2
    half = max(float(np.max(high - low)) / 2 * (1 + margin), 0.02)
    axis.set_xlim(centre[0] - half, centre[0] + half)
    axis.set_ylim(centre[1] - half, centre[1] + half)
    axis.set_aspect("equal", adjustable="box")


def _occluder_circle(axis: Any, occluder_m: Sequence[float] | None, label: str | None = "fruit (occluder)") -> None:
    if occluder_m is None:
        return
    from matplotlib.patches import Circle

    radius = float(occluder_m[3]) if len(occluder_m) > 3 else OCCLUDER_RADIUS_M
    axis.add_patch(
        Circle(
            (float(occluder_m[0]), float(occluder_m[1])),
            radius,
            facecolor="tab:orange",
            edgecolor="darkorange",
            alpha=0.45,
            lw=1.2,
            label=label,
            gid="occluder",
            zorder=1,
        )
    )


def draw_path_panel(
    axis: Any, log: RepetitionLog, title: str, occluder_m: Sequence[float] | None = None, legend: bool = True
) -> None:
    """The fused x-y path of one repetition with S(P), S(Q), the truth, the occluded stretch and the fruit."""
    from matplotlib.patches import Ellipse

    stamps, estimate, P, Q = _live(log)
    axis.set_title(title, fontsize=10)
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    if stamps.size == 0:
        axis.text(0.5, 0.5, "no estimates", transform=axis.transAxes, ha="center", va="center")
        return
    truth = log.truth_at(stamps) if _has_truth(log) else np.zeros((0, 3))
    extent = [estimate[:, :2], truth[:, :2]]
    if occluder_m is not None:
        extent.append(np.array([occluder_m[:2]], dtype=float))
    _square_limits(axis, np.concatenate(extent))  # before any ellipse: they never move the limits
    if truth.size:
        axis.plot(truth[:, 0], truth[:, 1], "--", color=TRUTH_COLOUR, lw=1.5, label="ground truth", zorder=2)
    axis.plot(estimate[:, 0], estimate[:, 1], "k-", lw=1.2, label="fused estimate", zorder=3)
    occluded = _occluded_stamps(log)
    if occluded.size:
        at = np.stack([np.interp(occluded, stamps, estimate[:, k]) for k in range(2)], axis=-1)
        axis.plot(at[:, 0], at[:, 1], "x", color=OCCLUDED_COLOUR, ms=4, mew=0.8, label="occluded observation", zorder=4)
    _occluder_circle(axis, occluder_m)
    view = min(np.diff(axis.get_xlim())[0], np.diff(axis.get_ylim())[0])
    larger = {"S(P)": 0, "S(Q)": 0}
    indices = np.unique(np.linspace(0, stamps.size - 1, ELLIPSE_TICKS + 2).astype(int)[1:-1])
    for name, covariances, colour in (("S(Q)", Q, Q_COLOUR), ("S(P)", P, P_COLOUR)):
        for n, index in enumerate(indices):
            width, height, angle = ellipse_axes_xy(covariances[index])
            exceeds = height > view
            larger[name] += exceeds
            # A light fill: one that covers the whole view tints it (lighter still, as they overlap).
            axis.add_patch(
                Ellipse(
                    tuple(estimate[index, :2]),
                    width,
                    height,
                    angle=angle,
                    facecolor=colour,
                    edgecolor=colour,
                    alpha=0.1 / indices.size if exceeds else 0.06,
                    lw=0,
                    gid=name,
                    clip_on=True,
                    zorder=1,
                )
            )
            axis.add_patch(
                Ellipse(
                    tuple(estimate[index, :2]),
                    width,
                    height,
                    angle=angle,
                    fill=False,
                    edgecolor=colour,
                    lw=0.9,
                    gid=name,
                    clip_on=True,
                    zorder=2,
                    label=f"{name} (1 sigma, x-y)" if n == 0 else None,
                )
            )
    notes = [f"{name} larger than the view at {count}/{indices.size} ticks" for name, count in larger.items() if count]
    if notes:
        axis.text(
            0.02,
            0.02,
            "\n".join(notes),
            transform=axis.transAxes,
            fontsize=7,
            va="bottom",
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0},
        )
    if legend:
        axis.legend(loc="upper right", fontsize=7, framealpha=0.8)


def draw_det_P_panel(axis: Any, logs: Sequence[RepetitionLog], title: str) -> None:
    """log10 det P(t) of every repetition on one axis, det P on the right-hand scale, occluded stretch shaded."""
    kinds = set()
    for index, log in enumerate(logs):
        t, det, kind = _det_P_curve(log)
        if not t.size:
            continue
        kinds.add(kind)
        colour = f"C{index % 10}"
        axis.plot(t, np.log10(np.maximum(det, 1e-300)), color=colour, lw=1.4, label=f"repetition {log.repetition}")
        window = _occluded_reference_window(log) if kind == "reference" else None
        spans = [window] if window is not None else (_occluded_spans_s(log) if kind == "clock" else [])
        _shade(axis, spans, colour=colour, label=f"occluded (rep. {log.repetition})")
    axis.set_xlabel("reference time (s)" if kinds == {"reference"} else "t (s)")
    axis.set_ylabel("log10 det P (m^6)")
    right = axis.secondary_yaxis(
        "right",
        functions=(
            lambda y: 10.0 ** np.asarray(y, dtype=float),
            lambda d: np.log10(np.maximum(np.asarray(d, dtype=float), 1e-300)),
        ),
    )
    right.set_yscale("log")
    right.set_ylabel("det P (m^6)")
    axis.set_title(title, fontsize=10)
    axis.grid(alpha=0.3)
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=7, loc="best")


def draw_paths_3d(
    axis: Any, logs: Sequence[RepetitionLog], title: str, occluder_m: Sequence[float] | None = None
) -> None:
    """The fused paths of all repetitions in 3-D with the ground truth and the fruit."""
    truth_drawn = False
    for index, log in enumerate(logs):
        stamps, estimate, _, _ = _live(log)
        if not stamps.size:
            continue
        axis.plot(
            estimate[:, 0],
            estimate[:, 1],
            estimate[:, 2],
            color=f"C{index % 10}",
            lw=1.2,
            label=f"fused, rep. {log.repetition}",
        )
        if _has_truth(log):
            truth = log.truth_at(stamps)
            axis.plot(
                truth[:, 0],
                truth[:, 1],
                truth[:, 2],
                "--",
                color=TRUTH_COLOUR,
                lw=1.0,
                label=None if truth_drawn else "ground truth",
            )
            truth_drawn = True
        occluded = _occluded_stamps(log)
        if occluded.size:
            at = np.stack([np.interp(occluded, stamps, estimate[:, k]) for k in range(3)], axis=-1)
            axis.scatter(at[:, 0], at[:, 1], at[:, 2], color=OCCLUDED_COLOUR, marker="x", s=6, lw=0.6)
    if occluder_m is not None:
        axis.scatter(
            [occluder_m[0]],
            [occluder_m[1]],
            [occluder_m[2]],
            s=120,
            color="tab:orange",
            alpha=0.6,
            edgecolor="darkorange",
            label="fruit",
        )
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    axis.set_zlabel("z (m)")
    axis.set_title(title, fontsize=10)
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=7, loc="upper left")


def draw_camera_xy(
    axis: Any, logs: Sequence[RepetitionLog], title: str, arrows: int = 12, occluder_m: Sequence[float] | None = None
) -> None:
    """The camera's x-y path per repetition with its optical axis (arrows, x-y part), the target path in grey."""
    for index, log in enumerate(logs):
        positions, optical, _ = _optical_axes(log)
        colour = f"C{index % 10}"
        if positions.size:
            axis.plot(positions[:, 0], positions[:, 1], color=colour, lw=1.2, label=f"camera, rep. {log.repetition}")
            axis.plot(*positions[0, :2], "o", color=colour, ms=4)
            chosen = np.unique(np.linspace(0, positions.shape[0] - 1, arrows).astype(int))
            axis.quiver(
                positions[chosen, 0],
                positions[chosen, 1],
                optical[chosen, 0],
                optical[chosen, 1],
                color=colour,
                angles="xy",
                scale_units="xy",
                scale=8.0,
                width=0.004,
                alpha=0.8,
            )
        stamps, estimate, _, _ = _live(log)
        if index == 0 and stamps.size:
            axis.plot(estimate[:, 0], estimate[:, 1], color="0.6", lw=1.0, label="fused path (rep. 1)")
    _occluder_circle(axis, occluder_m, label="fruit")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_title(title, fontsize=10)
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=7, loc="best")


def draw_camera_angles(azimuth: Any, elevation: Any | None, logs: Sequence[RepetitionLog]) -> None:
    """Azimuth (and elevation, on its own axis or dashed on the same) of the optical axis over time."""
    for index, log in enumerate(logs):
        _, optical, times = _optical_axes(log)
        if not optical.size:
            continue
        colour = f"C{index % 10}"
        az = np.degrees(np.unwrap(np.arctan2(optical[:, 1], optical[:, 0])))
        el = np.degrees(np.arcsin(np.clip(optical[:, 2], -1.0, 1.0)))
        azimuth.plot(times, az, color=colour, lw=1.2, label=f"azimuth, rep. {log.repetition}")
        (elevation or azimuth).plot(
            times,
            el,
            "--" if elevation is None else "-",
            color=colour,
            lw=1.2,
            label=f"elevation, rep. {log.repetition}",
        )
        _shade(azimuth, _occluded_spans_s(log), colour=colour, label=None)
        if elevation is not None:
            _shade(elevation, _occluded_spans_s(log), colour=colour, label=None)
    for axis in (azimuth, elevation):
        if axis is not None:
            axis.set_xlabel("t (s)")
            axis.grid(alpha=0.3)
    if elevation is None:
        azimuth.set_ylabel("optical axis angle (deg)")
        azimuth.set_title("optical axis: azimuth (solid), elevation (dashed)", fontsize=10)
    else:
        azimuth.set_ylabel("azimuth of the optical axis (deg)")
        elevation.set_ylabel("elevation of the optical axis (deg)")
    if azimuth.get_legend_handles_labels()[0]:
        azimuth.legend(fontsize=7, loc="best")


def _learned_error(log: RepetitionLog) -> tuple[FloatArray, FloatArray] | None:
    """Reference times (n,) and the learned estimate's error (n,) m, or None without truth or record."""
    if not _has_truth(log) or log.record is None:
        return None
    reference_s, estimate, _ = learned_estimate(log.record)
    return reference_s, np.linalg.norm(estimate - log.truth_on_stroke(reference_s), axis=1)


def draw_learned_error(axis: Any, logs: Sequence[RepetitionLog], title: str) -> bool:
    """The learned estimate's error over the reference time, per repetition; False when nothing to draw."""
    drawn = False
    for index, log in enumerate(logs):
        error = _learned_error(log)
        if error is None:
            continue
        colour = f"C{index % 10}"
        axis.plot(error[0], error[1] * 1e3, color=colour, lw=1.2, label=f"repetition {log.repetition}")
        window = _occluded_reference_window(log)
        _shade(axis, [window] if window is not None else [], colour=colour, label=f"occluded (rep. {log.repetition})")
        drawn = True
    axis.set_xlabel("reference time (s)")
    axis.set_ylabel("|learned estimate - truth| (mm)")
    axis.set_title(title, fontsize=10)
    axis.grid(alpha=0.3)
    if drawn:
        axis.legend(fontsize=7, loc="best")
    else:
        axis.text(0.5, 0.5, "no ground truth (a real camera)", transform=axis.transAxes, ha="center", va="center")
    return drawn


def draw_live_error(axis: Any, logs: Sequence[RepetitionLog], title: str) -> None:
    """The live estimate's error against the truth at its stamps, over time since the start."""
    for index, log in enumerate(logs):
        stamps, estimate, _, _ = _live(log)
        if not stamps.size or not _has_truth(log):
            continue
        colour = f"C{index % 10}"
        error = np.linalg.norm(estimate - log.truth_at(stamps), axis=1)
        axis.plot(_seconds(log, stamps), error * 1e3, color=colour, lw=1.0, label=f"repetition {log.repetition}")
        _shade(axis, _occluded_spans_s(log), colour=colour, label=f"occluded (rep. {log.repetition})")
    axis.set_xlabel("t (s)")
    axis.set_ylabel("|live estimate - truth| (mm)")
    axis.set_title(title, fontsize=10)
    axis.grid(alpha=0.3)
    if axis.get_legend_handles_labels()[0]:
        axis.legend(fontsize=7, loc="best")


# -------------------------------------------------------------------------------------------- the figures


def build_figures(
    experiment: str, logs: Sequence[RepetitionLog], occluder_m: Sequence[float] | None = None
) -> dict[str, Any]:
    """The matplotlib figures of :func:`save_figures`, by file name, unsaved (the caller closes them).

    ``occluder_m``: the fruit's centre (x, y, z) in m, optionally followed by its radius."""
    plt = _pyplot()
    logs = list(logs)
    figures: dict[str, Any] = {}
    caption = "blue: S(P), red: S(Q) (1 sigma, x-y marginals); red crosses: occluded observations"
    n = max(len(logs), 1)

    figure, axes = plt.subplots(1, n, figsize=(5 * n, 5), squeeze=False, layout="constrained")
    # strict=False: a run without repetitions still gets its one (empty) panel.
    for index, (axis, log) in enumerate(zip(axes[0], logs, strict=False)):
        draw_path_panel(axis, log, f"{experiment}: repetition {log.repetition}", occluder_m, legend=index == 0)
    figure.suptitle(f"{experiment}: fused paths; {caption}", fontsize=10)
    figures[f"paths_{experiment}.png"] = figure

    figure = plt.figure(figsize=(7, 6), layout="constrained")
    draw_paths_3d(figure.add_subplot(projection="3d"), logs, f"{experiment}: fused paths in 3-D", occluder_m)
    figures[f"paths3d_{experiment}.png"] = figure

    figure, axis = plt.subplots(figsize=(8, 4.5), layout="constrained")
    draw_det_P_panel(axis, logs, f"{experiment}: det P(t) per repetition")
    figures[f"det_P_{experiment}.png"] = figure

    figure, grid = plt.subplots(2, 2, figsize=(11, 8), layout="constrained")
    draw_camera_xy(grid[0][0], logs, "camera path and optical axis (x-y)", occluder_m=occluder_m)
    for index, log in enumerate(logs):
        positions, _, times = _optical_axes(log)
        if positions.size:
            grid[0][1].plot(times, positions[:, 2], color=f"C{index % 10}", label=f"repetition {log.repetition}")
            _shade(grid[0][1], _occluded_spans_s(log), colour=f"C{index % 10}", label=None)
    grid[0][1].set_xlabel("t (s)")
    grid[0][1].set_ylabel("camera height z (m)")
    grid[0][1].grid(alpha=0.3)
    if grid[0][1].get_legend_handles_labels()[0]:
        grid[0][1].legend(fontsize=7)
    draw_camera_angles(grid[1][0], grid[1][1], logs)
    figure.suptitle(f"{experiment}: camera position and viewing direction (shaded: occluded)", fontsize=10)
    figures[f"camera_{experiment}.png"] = figure

    if any(_has_truth(log) for log in logs):
        figure, (learned, live) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
        draw_learned_error(learned, logs, "learned estimate (on the stroke)")
        draw_live_error(live, logs, "live estimate")
        figure.suptitle(f"{experiment}: path error", fontsize=10)
        figures[f"error_{experiment}.png"] = figure

    figure = plt.figure(figsize=(max(18.0, 5.0 * n), 10), layout="constrained")
    top, bottom = figure.subfigures(2, 1, height_ratios=[1.15, 1.0])
    paths = top.subplots(1, n, squeeze=False)[0]
    # strict=False: a run without repetitions still gets its one (empty) panel.
    for index, (axis, log) in enumerate(zip(paths, logs, strict=False)):
        draw_path_panel(axis, log, f"repetition {log.repetition}", occluder_m, legend=index == 0)
    panels = bottom.subplots(1, 4)
    draw_det_P_panel(panels[0], logs, "det P(t)")
    panels[1].remove()
    draw_paths_3d(bottom.add_subplot(1, 4, 2, projection="3d"), logs, "fused paths (3-D)", occluder_m)
    draw_camera_xy(panels[2], logs, "camera and optical axis", occluder_m=occluder_m)
    if not (any(_has_truth(log) for log in logs) and draw_learned_error(panels[3], logs, "path error")):
        panels[3].clear()
        draw_camera_angles(panels[3], None, logs)
    figure.suptitle(f"{experiment}: {caption}", fontsize=11)
    figures[f"summary_{experiment}.png"] = figure
    return figures


def save_figures(
    folder: Path, experiment: str, logs: list[RepetitionLog], occluder_m: Sequence[float] | None = None
) -> list[Path]:
    """Writes the figures of :func:`build_figures` into ``folder``; returns the files.

    Raises :class:`PlotsUnavailable` without matplotlib, before it writes anything."""
    plt = _pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for name, figure in build_figures(experiment, logs, occluder_m).items():
        path = folder / name
        figure.savefig(path, dpi=110)
        plt.close(figure)
        written.append(path)
    return written
