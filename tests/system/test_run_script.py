"""``./run``'s setup: each command installs the extras it needs, once, and completes a venv that lacks some.

The venv is a stand-in whose ``python`` and ``laif`` record their arguments (no pip runs): what ``./run``
asks pip to install, and when, is what is tested.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

RECORDER = """#!/usr/bin/env bash
echo "$(basename "$0") $*" >> "$(dirname "$0")/../calls"
"""


@pytest.fixture
def venv(tmp_path: Path) -> Path:
    folder = tmp_path / "venv"
    (folder / "bin").mkdir(parents=True)
    for name in ("python", "laif"):
        (folder / "bin" / name).write_text(RECORDER)
        (folder / "bin" / name).chmod(0o755)
    return folder


def run(venv: Path, *args: str, extras: str | None = None) -> list[str]:
    """The calls one ``./run ARGS`` made into the venv (pip installs and the command)."""
    calls = venv / "calls"
    calls.unlink(missing_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "LAIF_EXTRAS"}
    env["LAIF_VENV"] = str(venv)
    if extras is not None:
        env["LAIF_EXTRAS"] = extras
    subprocess.run([str(REPO / "run"), *args], env=env, check=True, capture_output=True, timeout=60)
    return calls.read_text().splitlines()


def installs(calls: list[str]) -> list[str]:
    return [
        c.removeprefix("python -m pip install --quiet -e ")
        for c in calls
        if c.startswith("python -m pip install --quiet -e ")
    ]


def test_the_demo_installs_the_core_and_plots_and_the_tests_add_the_rest_once(venv: Path) -> None:
    assert installs(run(venv, "demo", "--reps", "1")) == [".[plots]"]
    assert run(venv, "demo", "--reps", "1") == ["laif demo --reps 1"]  # installed: the demo runs at once
    assert run(venv, "laif", "schemas") == ["laif schemas"]  # the other commands need no more
    # The tests need more: the missing extras are installed, with the ones the venv had.
    first_test = run(venv, "test", "-q")
    assert installs(first_test) == [".[dev,perception,plots]"] and first_test[-1] == "python -m pytest -q"
    assert run(venv, "test", "-q") == ["python -m pytest -q"]
    assert run(venv, "demo") == ["laif demo"]  # a venv with everything is not reinstalled for the demo
    assert (venv / "calls").read_text().count("laif.tools.compile_kernels") == 0


def test_a_changed_pyproject_or_an_explicit_extra_installs_again(venv: Path) -> None:
    assert installs(run(venv, "test")) == [".[dev,perception,plots]"]
    # LAIF_EXTRAS replaces what the command installs; the extras the venv has are kept.
    assert installs(run(venv, "laif", "certs", extras="lab")) == [".[dev,lab,perception,plots]"]
    [stamp] = venv.glob(".laif-installed-*")
    stamp.rename(venv / ".laif-installed-0000000000000000")  # as after an edit of pyproject.toml
    calls = run(venv, "demo")
    assert installs(calls) == [".[plots]"] and "python -m laif.tools.compile_kernels" in calls
    assert [p.name for p in venv.glob(".laif-installed-*")] == [stamp.name]
