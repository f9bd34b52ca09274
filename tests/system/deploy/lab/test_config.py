"""The lab's systemd units pass ``systemd-analyze verify`` (skipped where systemd-analyze is missing)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[4] / "deploy"


def test_the_systemd_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("no systemd-analyze")
    names = []
    for unit in sorted((DEPLOY / "systemd").glob("*.service")):
        name = unit.name.replace("@.service", "@sim.service")
        # The venv's interpreter, which exists here, in place of the lab's /opt/laif one.
        (tmp_path / name).write_text(unit.read_text().replace("/opt/laif/.venv/bin/python", sys.executable))
        names.append(name)
    # Not its exit status (check=False): the lines that name a laif unit are the test.
    result = subprocess.run(
        [analyze, "verify", "--man=no", *names], cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False
    )
    output = (result.stdout + result.stderr).splitlines()
    problems = [line for line in output if "laif-" in line]  # unknown keys, bad values, wrong sections...
    assert problems == [], "\n".join(output)
