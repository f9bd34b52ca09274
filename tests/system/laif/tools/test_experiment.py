"""``laif experiment`` on a running simulated cell, with the live view beside it (``--viz``).

The cell is the demo's (its services launched from a host map on a fresh router); the experiment is the
command a lab runs, as a process of its own, with stdin closed (repetition 1 ends on ``--first-duration``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from laif.common.bus import free_loopback_endpoint, free_loopback_port
from laif.demo.run import CELL, DemoOptions, write_host_map
from laif.deployment.supervisor import Launcher

pytestmark = pytest.mark.slow


def test_the_experiment_runs_the_repetitions_and_its_live_view_comes_and_goes(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    map_path = write_host_map(
        tmp_path / "cell", "no_occlusion", DemoOptions(out=tmp_path, path_duration_s=3.0), endpoint
    )
    port, out = free_loopback_port(), tmp_path / "run"
    with open(tmp_path / "services.log", "w") as log, Launcher(map_path, output=log) as launcher:
        launcher.wait_until_alive(timeout_s=60.0)
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "laif",
                "experiment",
                "--connect",
                endpoint,
                "--cell",
                CELL,
                "--reps",
                "2",
                "--first-duration",
                "3",
                "--out",
                str(out),
                "--viz",
                str(port),
                "--json",
            ],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=240,
            check=False,
        )
    assert result.returncode == 0, result.stderr
    assert f"live view on ws://localhost:{port}" in result.stderr
    rows = json.loads(result.stdout)
    assert [row["rep"] for row in rows] == [1, 2]
    assert rows[1]["mean_det_P"] < rows[0]["mean_det_P"]  # the second look, with a model, is surer
    summary = json.loads((out / "summary.json").read_text())
    assert summary["cell"] == CELL and len(summary["rows"]) == 2
    viz_log = (out / "viz.log").read_text()
    assert "ready" in viz_log and "stopped" in viz_log and "Traceback" not in viz_log
