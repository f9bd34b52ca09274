"""Fuse a CSV of recorded observations (one camera's fingertip pixels and depths, the camera's pose at each)
repetition by repetition, as the fusion service would, and keep the models in a store.

    python examples/fuse_observations_csv.py OBSERVATIONS.csv STORE_DIR [SIGMA_PX SIGMA_DEPTH_M]

The columns are those of :func:`laif.common.repetition.offline.read_observations_csv`; the camera is the ZED 2
at HD720 (the undistorted pixels), its noise the one given (default: the paper's assumed 40 px, 0.3 m).
"""

from __future__ import annotations

import sys
from pathlib import Path

from laif.common.messages import CameraNoise
from laif.common.reference import ZED2_HD720_PINHOLE
from laif.common.repetition.offline import fuse_repetition, read_observations_csv
from laif.services.fusion.store import ModelStore


def main(observations: Path, store_dir: Path, noise: CameraNoise | None) -> None:
    store = ModelStore(store_dir)
    records = []
    for observed in read_observations_csv(observations, ZED2_HD720_PINHOLE, noise):
        record = fuse_repetition(observed, records)
        records.append(record)
        store.save(record)
        stats = record.stats
        spread = "-" if stats.person_spread_m is None else f"{stats.person_spread_m * 1e3:.1f} mm"
        print(
            f"repetition {record.repetition}: {stats.ticks} ticks, the skill known to "
            f"{(stats.skill_uncertainty_m or 0.0) * 1e3:.1f} mm, the person's spread {spread}"
        )
    print(f"models in {store_dir}")


if __name__ == "__main__":
    sigma = (
        None
        if len(sys.argv) < 5
        else CameraNoise(sigma_u_px=float(sys.argv[3]), sigma_v_px=float(sys.argv[3]), sigma_depth_m=float(sys.argv[4]))
    )
    main(Path(sys.argv[1]), Path(sys.argv[2]), sigma)
