"""pyproject.toml's package list against the tree: an installed (non-editable) laif carries every package."""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_every_package_of_the_tree_is_listed_for_the_wheel() -> None:
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setuptools["packages"])
    for name, folder in setuptools["package-dir"].items():
        if name == "laif.deploy":  # data, its folders listed as they are
            continue
        for init in (REPO / folder).rglob("__init__.py"):
            package = ".".join([name, *init.parent.relative_to(REPO / folder).parts])
            assert package in listed, (
                f"{package} ({init.parent.relative_to(REPO)}) is not in [tool.setuptools] packages"
            )
