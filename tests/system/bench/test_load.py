"""``laif bench load``'s cell measurement: the simulated cell, the recorder with the scene and laif viz with a
client, all running, the bridge's loop at the deployment's priority where permitted."""

from __future__ import annotations

import os
import resource
from pathlib import Path

import pytest

from laif.bench.load import measure_cell

pytestmark = pytest.mark.slow


def test_the_whole_robot_pc_load_runs_a_repetition_and_reports_its_figures(tmp_path: Path) -> None:
    figures = measure_cell(tmp_path, reps=1, duration_s=3.0)
    assert figures["loop_cycles"] > 0.5 * figures["window_s"] / 0.002  # the 2 ms loop ran throughout
    assert figures["overruns"] >= 0 and figures["loop_period_error_us_p99"] >= 0.0
    assert isinstance(figures["dropped_ticks"], int)
    # Every observation steered reached the bridge: capture -> twist leaves the viewpoint -> the bridge applies it.
    assert 0.0 < figures["observation_to_twist_ms_p50"] <= figures["observation_to_applied_twist_ms_p50"]
    # The connected Foxglove client got the live scene: the camera's pose and the metrics at their rates.
    assert figures["viz_messages_per_s"]["/tf"] > 5.0 and figures["viz_messages_per_s"]["/metrics"] > 5.0
    # The real-time priority is taken where the process may (root, or LimitRTPRIO), and said when not.
    limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    assert figures["realtime"] is (os.geteuid() == 0 or limit == resource.RLIM_INFINITY or limit >= 80)
    assert (tmp_path / "no_occlusion" / "session.mcap").stat().st_size > 0
