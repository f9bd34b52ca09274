"""The whole tree is lint-clean and formatted: ``ruff check`` and ``ruff format --check`` with pyproject's settings.

The venv's ruff (the ``dev`` extra pins it: another version may lint and format differently), run from the
repository root as a developer runs it; a failure shows ruff's own report. ``ruff check --fix .`` and
``ruff format .`` repair most of it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
RUFF = Path(sys.executable).with_name("ruff")


def _ruff(*args: str) -> subprocess.CompletedProcess[str]:
    if not RUFF.exists():
        pytest.skip(f"no ruff beside {sys.executable} (pip install -e '.[dev]')")
    # --no-cache: the suite writes nothing into the tree.
    return subprocess.run(
        [str(RUFF), *args, "--no-cache", "."], cwd=REPO, capture_output=True, text=True, timeout=120, check=False
    )


def _version() -> str:
    return subprocess.run([str(RUFF), "--version"], capture_output=True, text=True, timeout=30, check=True).stdout


def test_ruff_check_finds_nothing() -> None:
    result = _ruff("check")
    assert result.returncode == 0, f"ruff check . ({_version().strip()}):\n{result.stdout}{result.stderr}"


def test_the_tree_is_formatted() -> None:
    result = _ruff("format", "--check")
    assert result.returncode == 0, f"ruff format --check . ({_version().strip()}):\n{result.stdout}{result.stderr}"
