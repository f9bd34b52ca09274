"""Identifying a camera's pixel and depth noise from data, as a lab does: a fingertip held still in view.

Why a still fingertip, and not the ChArUco board or the repetitions'
innovations. What fusion needs is the noise of what it fuses: the fingertip
detector's pixel jitter and the depth camera's noise at the fingertip. A
board's corners are found to a tenth of a pixel, an order of magnitude better
than a hand landmark, so they would make fusion overconfident. The
innovations of the repetitions mix the camera's noise with the person's own
spread and the model's error, which the spread estimate (:mod:`laif.common.spread`)
must tell apart from the noise: taken from there, the noise would absorb the
spread. A fingertip held still, with the camera still, shows the detector and
the depth camera alone (with the hand's physiological tremor, a fraction of a
millimetre, which a conservative noise may well include).

The estimate: each of ``u``, ``v`` and the depth minus its running median
over ``window_s`` (a slow drift of the hand is not noise), and the standard
deviation of the residuals without those beyond four robust standard
deviations (1.4826 times their median absolute deviation: a detector glitch
does not inflate it), corrected for the median's own share of each residual.
Depth holes (no depth) are counted, not used.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from laif.common.errors import LaifError
from laif.common.geometry import FloatArray
from laif.common.messages import CameraNoise, FingertipObservation

#: The fewest frames of the hand an identification accepts: each std is then known to about 10 %.
MIN_FRAMES = 40
_MAD_TO_SIGMA = 1.4826


class NoiseIdentificationError(LaifError):
    """The observations cannot identify the noise (names why: too few frames, no depth, a moving hand)."""


@dataclass(frozen=True)
class NoiseIdentification:
    """What a still fingertip says about the camera's noise.

    Attributes
    ----------
    noise : the identified pixel and depth noise.
    frames : observations of the hand used; ``depth_frames`` those with a depth.
    depth_hole_fraction : the share of the hand's frames without a depth.
    relative_std_error : the relative standard error of each identified std (about ``1 / sqrt(2 (n - 1))``).
    drift_px : how far the fingertip's pixel drifted over the capture (the running median's range): a hand
        that moved more than a few pixels was not held still.
    """

    noise: CameraNoise
    frames: int
    depth_frames: int
    depth_hole_fraction: float
    relative_std_error: float
    drift_px: float

    def as_dict(self) -> dict[str, object]:
        return {
            "noise": self.noise.model_dump(),
            "frames": self.frames,
            "depth_frames": self.depth_frames,
            "depth_hole_fraction": self.depth_hole_fraction,
            "relative_std_error": self.relative_std_error,
            "drift_px": self.drift_px,
        }


def running_median(t_s: FloatArray, values: FloatArray, window_s: float) -> FloatArray:
    """The median of ``values`` (n,) over the samples within ``window_s / 2`` of each sample time (n,)."""
    t_s, values = np.asarray(t_s, dtype=float), np.asarray(values, dtype=float)
    low = np.searchsorted(t_s, t_s - window_s / 2, side="left")
    high = np.searchsorted(t_s, t_s + window_s / 2, side="right")
    return np.array([np.median(values[a:b]) for a, b in zip(low, high, strict=True)])


def robust_std(t_s: FloatArray, values: FloatArray, window_s: float) -> tuple[float, float]:
    """(std, drift) of ``values`` (n,) sampled at ``t_s`` (n,): the std of the residuals from the running median,
    those beyond 4 robust stds (1.4826 times the median absolute deviation) left out as glitches, corrected for
    the median's own share of each residual; and the running median's range (see the module docstring)."""
    trend = running_median(t_s, values, window_s)
    residual = np.asarray(values, dtype=float) - trend
    robust = _MAD_TO_SIGMA * float(np.median(np.abs(residual - np.median(residual))))
    kept = residual[np.abs(residual) <= 4.0 * robust] if robust > 0 else residual
    low = np.searchsorted(t_s, t_s - window_s / 2, side="left")
    high = np.searchsorted(t_s, t_s + window_s / 2, side="right")
    # The median of m samples takes about pi / (2 m) of each one's variance, and the residual lacks it.
    share = float(np.mean(np.pi / (2.0 * (high - low))))
    sigma = math.sqrt(float(np.mean(kept**2)) / max(1.0 - share, 0.5)) if kept.size else 0.0
    return sigma, float(trend.max() - trend.min())


def identify_camera_noise(
    observations: Sequence[FingertipObservation], window_s: float = 2.0, max_drift_px: float = 20.0
) -> NoiseIdentification:
    """The camera's noise from the observations of a fingertip held still, with the camera still.

    Parameters
    ----------
    observations : the camera's observations over a few seconds (frames without the hand are skipped).
    window_s : the running median's window: a drift slower than this is the hand's, not noise.
    max_drift_px : a larger drift of the pixel means the hand moved (refused).

    Raises
    ------
    NoiseIdentificationError
        With fewer than :data:`MIN_FRAMES` frames of the hand or of its depth, or when the hand moved.
    """
    seen = sorted((o for o in observations if o.hand_detected and o.pixel_uv_px is not None), key=lambda o: o.stamp_ns)
    if len(seen) < MIN_FRAMES:
        raise NoiseIdentificationError(
            f"{len(seen)} frames showed the fingertip; at least {MIN_FRAMES} are "
            "needed (hold the fingertip still in view, a few seconds)"
        )
    t = (np.array([o.stamp_ns for o in seen], dtype=np.int64) - seen[0].stamp_ns) / 1e9
    pixels = np.array([o.pixel_uv_px for o in seen], dtype=float)
    sigma_u, drift_u = robust_std(t, pixels[:, 0], window_s)
    sigma_v, drift_v = robust_std(t, pixels[:, 1], window_s)
    with_depth = np.array([o.depth_m is not None for o in seen])
    if np.count_nonzero(with_depth) < MIN_FRAMES:
        raise NoiseIdentificationError(
            f"{np.count_nonzero(with_depth)} of {len(seen)} frames of the fingertip had a "
            f"depth; at least {MIN_FRAMES} are needed (is the fingertip within the "
            "depth camera's range?)"
        )
    depths = np.array([o.depth_m for o in seen if o.depth_m is not None], dtype=float)
    sigma_depth, _ = robust_std(t[with_depth], depths, window_s)
    drift = max(drift_u, drift_v)
    # The running median wanders by itself with the noise: a few of its own stds are not the hand's motion.
    per_window = len(seen) * min(window_s / max(float(t[-1]), 1e-9), 1.0)
    wander = 6.0 * max(sigma_u, sigma_v) * math.sqrt(math.pi / (2.0 * max(per_window, 1.0)))
    if drift > max(max_drift_px, wander):
        raise NoiseIdentificationError(
            f"the fingertip moved by {drift:.0f} px during the capture (more than "
            f"{max(max_drift_px, wander):.0f} px): hold it still, with the camera still"
        )
    floor = 1e-6  # an exact (simulated) camera still has a positive noise
    noise = CameraNoise(
        sigma_u_px=max(sigma_u, floor), sigma_v_px=max(sigma_v, floor), sigma_depth_m=max(sigma_depth, floor)
    )
    return NoiseIdentification(
        noise,
        len(seen),
        int(depths.size),
        1.0 - depths.size / len(seen),
        1.0 / math.sqrt(2.0 * (min(len(seen), depths.size) - 1)),
        drift,
    )
