"""A hand at rest (common/repetition/rest.py): a still fingertip is one, a slow drift is not, and the rest after a
motion is found where it begins."""

from __future__ import annotations

import numpy as np

from laif.common.repetition.rest import is_rest, trailing_rest

PERIOD_S = 0.072
NOISE = np.array([0.003, 0.003, 0.015])
INFORMATION = np.diag(1.0 / NOISE**2)


def seen(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return points + rng.normal(size=points.shape) * NOISE, np.broadcast_to(INFORMATION, (len(points), 3, 3))


def test_a_still_fingertip_is_at_rest_and_a_slow_drift_is_not() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 1.0, PERIOD_S)
    still = [is_rest(*seen(np.zeros((t.size, 3)), rng), 0.001, t) for _ in range(200)]
    assert np.mean(still) > 0.97  # the drift's test is at the 0.99 level
    # 2 cm/s across the view for a second: 2 cm, within the noise of each observation but not of their fit.
    drifting = [is_rest(*seen(np.outer(t, [0.02, 0.0, 0.0]), rng), 0.001, t) for _ in range(200)]
    assert np.mean(drifting) < 0.05


def test_the_rest_after_a_motion_is_found_where_it_begins() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 5.0, PERIOD_S)
    # 10 cm at 5 cm/s, then still for 3 s.
    path = np.outer(np.minimum(t, 2.0) * 0.05, [1.0, 0.0, 0.0])
    starts = np.array([t[trailing_rest(*seen(path, rng), 0.001, t)] for _ in range(50)])
    # Within the noise: the last centimetre of the motion, a fifth of a second, may count as rest; now and then
    # (two stretches in a row out at the 0.99 level) the rest is found shorter than it is.
    assert 1.7 <= np.median(starts) <= 2.1 and np.all(starts >= 1.4) and np.mean(starts <= 2.6) >= 0.9
    # A motion up to its last observation has no rest but its last few (a third of a second: 2 cm, in the noise).
    moving = np.outer(t * 0.05, [1.0, 0.0, 0.0])
    assert trailing_rest(*seen(moving, rng), 0.001, t) >= t.size - 5
