"""The calibration commands as processes: a damaged image is one line that names the file."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from laif.calibration.images import write_image
from laif.calibration.render import Renderer, intrinsics_views
from laif.common.reference import ZED2_HD720
from support.calibration import BOARD


@pytest.fixture(scope="module")
def intrinsics_folder(renderer: Renderer, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 views of the board, as a person shows it to the camera (centre, edges, corners, tilted)."""
    folder = tmp_path_factory.mktemp("intrinsics")
    for index, camera_from_board in enumerate(intrinsics_views(BOARD.board(), ZED2_HD720, 15, seed=7)):
        write_image(folder / f"view_{index:02d}.png", renderer.render(camera_from_board, seed=index))
    return folder


def test_a_damaged_image_is_one_line_that_names_the_file(intrinsics_folder: Path, tmp_path: Path) -> None:
    """As a person meets it: the installed command, a truncated image among good ones."""
    images = tmp_path / "images"
    shutil.copytree(intrinsics_folder, images)
    damaged = images / "view_03.png"
    damaged.write_bytes(damaged.read_bytes()[:200])
    result = subprocess.run(
        [sys.executable, "-m", "laif", "calibrate", "intrinsics", "--images", str(images)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 1 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and str(damaged) in result.stderr, result.stderr
    assert result.stderr.startswith("laif calibrate: error: image ") and "damaged" in result.stderr
