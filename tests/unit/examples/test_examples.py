"""The examples/ scripts' input checks, in-process: a bad observations CSV is named with its line."""

from __future__ import annotations

from pathlib import Path

import pytest

from laif.common.reference import ZED2_HD720_PINHOLE
from laif.common.repetition.offline import CSV_COLUMNS, read_observations_csv


def test_a_bad_observations_csv_is_named_with_its_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text(",".join(CSV_COLUMNS) + "\n1,0.0,640,360,0.5,0,0,1,1,0,0,x\n")
    with pytest.raises(Exception, match=r"bad.csv, line 2"):
        read_observations_csv(bad, ZED2_HD720_PINHOLE)
    (tmp_path / "short.csv").write_text("repetition,t_s\n1,0\n")
    with pytest.raises(Exception, match="the header lacks u_px"):
        read_observations_csv(tmp_path / "short.csv", ZED2_HD720_PINHOLE)
