"""The layers of the tree hold: common <- services <- the tools, and no service imports another.

The contracts are ``.importlinter``'s, checked by import-linter on the tree as
it is installed (``common/``, ``services/``, ``client/``, ``bench/`` and ``deploy/`` under ``laif``, as
``package-dir`` maps them), so that a forbidden import fails the test suite.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
#: Where each top-level folder lives in the installed ``laif`` package (pyproject's package-dir).
INSTALLED_AS = {
    "laif": "laif",
    "common": "laif/common",
    "services": "laif/services",
    "bench": "laif/bench",
    "client": "laif/client",
    "deploy": "laif/deploy",
}


def _installed_tree(target: Path) -> Path:
    """Copy the sources into ``target`` laid out as the installed package; returns the folder to import from."""
    for folder, installed in INSTALLED_AS.items():
        shutil.copytree(
            REPO / folder,
            target / installed,
            dirs_exist_ok=True,
            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc"),
        )
    return target


def test_the_import_contracts_are_kept(tmp_path: Path) -> None:
    lint_imports = Path(sys.executable).with_name("lint-imports")
    if not lint_imports.exists():
        pytest.skip("import-linter is not installed (the dev extra installs it)")
    tree = _installed_tree(tmp_path / "tree")
    result = subprocess.run(
        [str(lint_imports), "--no-cache", str(REPO / ".importlinter")],
        cwd=tree,
        env={**os.environ, "PYTHONPATH": str(tree)},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_a_forbidden_import_breaks_the_contract(tmp_path: Path) -> None:
    lint_imports = Path(sys.executable).with_name("lint-imports")
    if not lint_imports.exists():
        pytest.skip("import-linter is not installed (the dev extra installs it)")
    tree = _installed_tree(tmp_path / "tree")
    viewpoint = tree / "laif/services/viewpoint/service.py"
    viewpoint.write_text(viewpoint.read_text() + "\nfrom laif.services.fusion import store  # noqa\n")
    result = subprocess.run(
        [str(lint_imports), "--no-cache", str(REPO / ".importlinter")],
        cwd=tree,
        env={**os.environ, "PYTHONPATH": str(tree)},
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode != 0
    assert "laif.services.viewpoint is not allowed to import laif.services.fusion" in result.stdout
