"""Roll a stored model out: the learned skill's path on its reference time, with its uncertainty, as CSV.

    python examples/roll_out_model.py STORE_DIR SKILL [REPETITION] > skill.csv

Columns: ``t_s, x_m, y_m, z_m, sigma_m`` (sigma: the square root of the trace of the next repetition's prior
covariance Q there: the skill's uncertainty plus the person's spread).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from laif.common.model import prior_from_record
from laif.common.settings import ModelSettings
from laif.services.fusion.store import ModelStore


def main(store_dir: Path, skill: str, repetition: int | None) -> None:
    store = ModelStore(store_dir)
    record = store.latest(skill) if repetition is None else store.load(skill, repetition)
    if record is None:
        raise SystemExit(f"{store_dir} holds no model of {skill!r}")
    prior = prior_from_record(record, record.model or ModelSettings())
    assert prior.x1 is not None
    t = np.arange(prior.x1.shape[0]) * prior.tick_s
    sigma = np.sqrt(np.trace(prior.Q, axis1=1, axis2=2))
    print("t_s,x_m,y_m,z_m,sigma_m")
    for row in np.column_stack([t, prior.x1, sigma])[::10]:
        print(",".join(f"{value:.6g}" for value in row))


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
