"""Settings of the whole suite; the fixtures are in tests/support (its modules with fixtures are registered here)."""

from __future__ import annotations

import os

# As the laif command does: single-threaded BLAS for LAIF's tiny matrices (before numpy is imported).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

pytest_plugins = ["support.bus", "support.lab", "support.calibration", "support.viewpoint", "support.viz"]
