"""The camera's noise from a fingertip held still (common/noise.py): Monte Carlo against known noise, a slow
drift and glitches left out, and the errors a lab would meet."""

from __future__ import annotations

import numpy as np
import pytest

from laif.common.messages import FingertipObservation
from laif.common.noise import MIN_FRAMES, NoiseIdentificationError, identify_camera_noise
from laif.common.observation import seen_fingertip
from laif.common.reference import ZED2_HD720_PINHOLE

PERIOD_S = 0.072


def still(
    rng: np.random.Generator,
    frames: int = 70,
    sigma_px: float = 3.0,
    sigma_depth_m: float = 0.015,
    holes: float = 0.05,
    drift_px_s: float = 0.0,
    glitches: float = 0.0,
) -> list[FingertipObservation]:
    observations = []
    for k in range(frames):
        u = 640.0 + drift_px_s * k * PERIOD_S + rng.normal(0.0, sigma_px)
        v = 360.0 + rng.normal(0.0, sigma_px)
        if rng.random() < glitches:
            u += rng.choice([-60.0, 60.0])
        depth = 0.5 + rng.normal(0.0, sigma_depth_m)
        observations.append(
            seen_fingertip(
                (u, v),
                np.nan if rng.random() < holes else depth,
                ZED2_HD720_PINHOLE,
                stamp_ns=1_000_000_000 + int(k * PERIOD_S * 1e9),
                camera="cam0",
                seq=k,
            )
        )
    return observations


def test_the_noise_is_found_without_bias_and_as_precisely_as_it_says() -> None:
    """Monte Carlo: 200 captures of 70 frames (5 s at 14 Hz); each std's mean within 3 % of the truth and its
    spread about the relative standard error the identification reports."""
    rng = np.random.default_rng(0)
    found = [identify_camera_noise(still(rng)) for _ in range(200)]
    values = np.array([[f.noise.sigma_u_px, f.noise.sigma_v_px, f.noise.sigma_depth_m] for f in found])
    np.testing.assert_allclose(values.mean(axis=0), [3.0, 3.0, 0.015], rtol=0.03)
    relative = values.std(axis=0) / values.mean(axis=0)
    assert np.all(relative < 1.3 * found[0].relative_std_error)
    assert found[0].frames == 70 and 0.0 < found[0].depth_hole_fraction < 0.2


def test_a_slow_drift_of_the_hand_and_detector_glitches_are_not_noise() -> None:
    rng = np.random.default_rng(1)
    drifting = np.mean([identify_camera_noise(still(rng, drift_px_s=2.0)).noise.sigma_u_px for _ in range(50)])
    assert drifting == pytest.approx(3.0, rel=0.05)
    glitchy = np.mean([identify_camera_noise(still(rng, glitches=0.03)).noise.sigma_u_px for _ in range(50)])
    assert glitchy == pytest.approx(3.0, rel=0.10)


def test_too_few_frames_no_depth_or_a_moving_hand_are_refused_saying_so() -> None:
    rng = np.random.default_rng(2)
    with pytest.raises(NoiseIdentificationError, match=f"at least {MIN_FRAMES} are needed"):
        identify_camera_noise(still(rng, frames=20))
    with pytest.raises(NoiseIdentificationError, match="had a depth"):
        identify_camera_noise(still(rng, holes=1.0))
    with pytest.raises(NoiseIdentificationError, match="the fingertip moved by"):
        identify_camera_noise(still(rng, drift_px_s=40.0))
    # Frames without the hand are skipped, not counted.
    lost = [
        FingertipObservation(
            stamp_ns=o.stamp_ns, camera="cam0", seq=o.seq, hand_detected=False, intrinsics=ZED2_HD720_PINHOLE
        )
        for o in still(rng, frames=30)
    ]
    with pytest.raises(NoiseIdentificationError, match="0 frames showed the fingertip"):
        identify_camera_noise(lost)
