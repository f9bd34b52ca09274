"""``laif bench cold-starts``: ``laif demo --reps 1`` run again and again, each from a cold start.

Each run is a fresh ``laif demo`` process that launches its own router and
services (both experiments, one repetition each) into a fresh run folder;
the main job must succeed every time (target: 20 of 20). Takes about 10
minutes (``--quick``: 3 runs).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

#: A demo run that takes longer than this has failed, s.
RUN_TIMEOUT_S = 600.0


def run(quick: bool = False) -> dict[str, Any]:
    runs = 3 if quick else 20
    durations: list[float] = []
    failures: list[str] = []
    with tempfile.TemporaryDirectory(prefix="laif-bench-cold-starts-") as folder:
        for index in range(runs):
            began = time.monotonic()
            try:
                finished = subprocess.run(
                    [sys.executable, "-m", "laif", "demo", "--reps", "1", "--out", str(Path(folder) / f"run-{index}")],
                    capture_output=True,
                    text=True,
                    timeout=RUN_TIMEOUT_S,
                    check=False,
                )
            except subprocess.TimeoutExpired:
                failures.append(f"run {index}: no result within {RUN_TIMEOUT_S:.0f} s")
                continue
            durations.append(time.monotonic() - began)
            if finished.returncode != 0:
                last = (finished.stderr.strip().splitlines() or ["(no output)"])[-1]
                failures.append(f"run {index}: exit {finished.returncode}: {last}")
    return {
        "demo_runs": runs,
        "demo_successes": runs - len(failures),
        "demo_failures": failures,
        "demo_run_s_p50": float(np.median(durations)) if durations else None,
        "demo_run_s_max": max(durations) if durations else None,
    }
