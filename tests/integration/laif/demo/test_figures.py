"""The run folder's figures (laif.demo.figures), on synthetic repetition logs: no demo run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from laif.demo.analysis import RepetitionLog
from laif.demo.figures import ELLIPSE_TICKS, build_figures, save_figures
from support.session import OCCLUDER, START_NS, make_log, occlusion_run


def patches(axis, gid: str) -> list:  # type: ignore[no-untyped-def]
    return [p for p in axis.patches if p.get_gid() == gid]


def close(figures: dict) -> None:  # type: ignore[type-arg]
    import matplotlib.pyplot as plt

    for figure in figures.values():
        plt.close(figure)


def test_every_ellipse_is_drawn_and_clipped_to_the_path() -> None:
    figures = build_figures("occlusion", occlusion_run(), occluder_m=OCCLUDER)
    try:
        first, second, third = figures["paths_occlusion.png"].axes[:3]
        # Repetition 1's S(P) (trace 1 m^2: 1-sigma ellipse 1.15 m wide) and repetition 2's S(Q): drawn, not dropped.
        big = [p for p in patches(first, "S(P)") if p.width > 1.0]
        assert len(big) == 2 * ELLIPSE_TICKS and all(p.get_clip_on() for p in big)
        assert len([p for p in patches(second, "S(Q)") if p.width > 1.0]) == 2 * ELLIPSE_TICKS
        assert len(patches(first, "S(Q)")) == len(patches(third, "S(P)")) == 2 * ELLIPSE_TICKS
        # The limits come from the path and the truth, not from the ellipses.
        for axis in (first, second, third):
            assert np.diff(axis.get_xlim())[0] < 0.5 and np.diff(axis.get_ylim())[0] < 0.5
        assert "larger than the view" in " ".join(text.get_text() for text in first.texts)
        # The fruit and the occluded observations are marked.
        assert len(patches(first, "occluder")) == 1
        assert any(line.get_label() == "occluded observation" for line in first.lines)
        assert not any(line.get_label() == "occluded observation" for line in second.lines)
        # A 3-D view, and the summary has a panel per repetition plus det P, 3-D, camera and error.
        assert figures["paths3d_occlusion.png"].axes[0].name == "3d"
        summary = figures["summary_occlusion.png"]
        assert len(summary.axes) >= 3 + 4 and any(axis.name == "3d" for axis in summary.axes)
        # det P: every repetition on one axis, the occluded stretch shaded.
        det_axis = figures["det_P_occlusion.png"].axes[0]
        assert len([line for line in det_axis.lines if line.get_label().startswith("repetition")]) == 3
        assert any(patch.get_label().startswith("occluded") for patch in det_axis.patches)
    finally:
        close(figures)


def test_save_figures_writes_the_run_folder(tmp_path: Path) -> None:
    written = save_figures(tmp_path / "occlusion", "occlusion", occlusion_run(), occluder_m=OCCLUDER)
    names = {path.name for path in written}
    assert names == {f"{kind}_occlusion.png" for kind in ("paths", "paths3d", "det_P", "camera", "error", "summary")}
    for path in written:
        assert path.parent == tmp_path / "occlusion" and path.stat().st_size > 10_000


def test_a_log_without_truth_still_gets_figures(tmp_path: Path) -> None:
    logs = [
        make_log(1, 1e-4 * np.eye(3), 1e4 * np.eye(3), truth=False, occluded=slice(10, 30)),
        make_log(2, 1e-5 * np.eye(3), 1e-4 * np.eye(3), truth=False),
    ]
    logs[1].record = None  # a repetition whose model was not stored: det P from the live estimates
    written = save_figures(tmp_path, "table_curve", logs)  # the experiment command passes no occluder
    names = {path.name for path in written}
    assert {
        "paths_table_curve.png",
        "det_P_table_curve.png",
        "camera_table_curve.png",
        "summary_table_curve.png",
    } <= names and "error_table_curve.png" not in names
    assert all(path.stat().st_size > 10_000 for path in written)


def test_an_empty_repetition_does_not_break_the_figures(tmp_path: Path) -> None:
    logs = [make_log(1, 1e-4 * np.eye(3), 1e-3 * np.eye(3)), RepetitionLog(2, START_NS, START_NS + 10**9)]
    written = save_figures(tmp_path, "active", logs)
    assert {path.name for path in written} >= {"paths_active.png", "det_P_active.png", "camera_active.png"}
