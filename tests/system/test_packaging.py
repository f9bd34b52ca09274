"""A non-editable install carries what the commands need: ``laif certs`` and ``laif demo`` from another folder.

The wheel is built from the repository and installed (without its
dependencies, which the test venv already has) into a folder that is put
first on ``PYTHONPATH``, so every ``laif`` process, the services the demo
launches included, runs the installed copy and not the repository.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The wheel built from the repository, and what the build printed."""
    wheels = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [*PIP, "wheel", "--no-deps", "--no-build-isolation", str(REPO), "-w", str(wheels)],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    [wheel] = wheels.glob("laif-*.whl")
    return wheel, build.stdout + build.stderr


@pytest.fixture(scope="module")
def installed(built: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment of a process that imports ``laif`` from a fresh non-editable install."""
    wheel, _output = built
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [*PIP, "install", "--no-deps", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    return {**os.environ, "PYTHONPATH": str(target)}


def _laif(args: list[str], env: dict[str, str], cwd: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "laif", *args],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


def test_the_build_prints_no_packaging_warning(built: tuple[Path, str]) -> None:
    """setuptools warns about a data folder that is not a declared package ("there is no concept of package data
    directory") and about a deprecated license table: neither may be left in the declaration."""
    _wheel, output = built
    # setuptools' warnings: a "...Warning: ..." line framed by "!!" (pip's own say "WARNING:").
    assert [line for line in output.splitlines() if "Warning" in line or "!!" in line] == [], output


def test_the_wheel_carries_every_deployment_file(built: tuple[Path, str]) -> None:
    wheel, _output = built
    with zipfile.ZipFile(wheel) as archive:
        shipped = {name.removeprefix("laif/deploy/") for name in archive.namelist() if name.startswith("laif/deploy/")}
    tracked = subprocess.run(
        ["git", "ls-files", "deploy"], cwd=REPO, capture_output=True, text=True, check=True, timeout=60
    ).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout")
    assert {path.removeprefix("deploy/") for path in tracked} <= shipped


def test_the_installed_package_is_the_one_imported(installed: dict[str, str], tmp_path: Path) -> None:
    found = subprocess.run(
        [sys.executable, "-c", "import laif.deploy, laif.common; print(laif.deploy.DEPLOY)"],
        env=installed,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    deploy = Path(found.stdout.strip())
    assert deploy.is_relative_to(Path(installed["PYTHONPATH"])), deploy
    assert (deploy / "sim.toml").is_file() and (deploy / "lab" / "zenoh" / "router.json5").is_file()
    assert (deploy / "lab" / "sysctl" / "90-laif-lab-link.conf").is_file()  # laif bench faults applies it


def test_laif_certs_runs_from_an_install(installed: dict[str, str], tmp_path: Path) -> None:
    result = _laif(["certs", "--out", str(tmp_path / "secrets")], installed, tmp_path, 120)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "secrets" / "credentials" / "operator.json5").is_file()


@pytest.mark.slow
def test_laif_demo_runs_from_an_install(installed: dict[str, str], tmp_path: Path) -> None:
    result = _laif(
        ["demo", "--reps", "1", "--experiment", "no_occlusion", "--out", str(tmp_path / "run")],
        installed,
        tmp_path,
        300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert (tmp_path / "run" / "summary.json").is_file()
    assert "no_occlusion" in result.stdout
