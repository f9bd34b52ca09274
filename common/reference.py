"""The reference cell of SPEC section 2: the values that the services' defaults, the simulated scene,
the offline simulations, the benchmarks and the tests all share, defined once."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from laif.common.geometry import FloatArray, look_at_rotation
from laif.common.messages import CameraIntrinsics, Joints6

# ZED 2 left camera at HD720 (factory calibration), the default of every source without its own calibration.
ZED2_HD720 = CameraIntrinsics(
    fx_px=533.895,
    fy_px=534.07,
    cx_px=632.69,
    cy_px=379.6325,
    width_px=1280,
    height_px=720,
    distortion_k1_k2_p1_p2_k3=(-0.0489421, 0.0208547, 0.000261529, -0.000580449, -0.00836067),
)
# The same camera without distortion: the simulated scene and the offline simulations image an ideal pinhole.
ZED2_HD720_PINHOLE = ZED2_HD720.model_copy(update={"distortion_k1_k2_p1_p2_k3": (0.0, 0.0, 0.0, 0.0, 0.0)})

# Pivot p_c of the camera motion and centre of the demonstrated path on the table (robot base frame, m).
PIVOT_M = (0.27, 0.15, 0.0)

# The camera's workspace (robot base frame, m): a box that encloses the UR5e's reach (0.85 m) above the base
# plane, its floor raised to the lowest camera height (the reference stops downward motion below 0.20 m). The
# robot bridge's [limits] defaults, and the region the offline simulation's camera keeps to.
MIN_CAMERA_HEIGHT_M = 0.20
WORKSPACE_LOWER_M = (-0.85, -0.85, 0.0)
WORKSPACE_UPPER_M = (0.85, 0.85, 1.0)

# The robot's joint configurations at the start of the three repetitions (SPEC section 6), rad.
REFERENCE_STARTS: tuple[Joints6, ...] = (
    (0.0205, -1.4097, -2.2172, -1.0383, 2.2139, -1.2630),
    (0.3533, -1.2308, -1.8594, -1.5464, 1.9796, -1.5163),
    (1.7741, -0.9472, -1.8968, -2.1336, 1.0459, 0.5071),
)


@dataclass(frozen=True)
class CameraStart:
    """Start pose of a repetition: on a sphere about the pivot, looking at it."""

    distance_m: float
    azimuth_deg: float
    elevation_deg: float

    def pose(self, pivot: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Camera position (3,) and world-from-camera rotation (3, 3) about ``pivot`` (3,)."""
        az, el = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        position = pivot + self.distance_m * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return position, look_at_rotation(position, pivot)


# The simulated camera's start poses of successive repetitions (cycled), about PIVOT_M.
DEFAULT_STARTS = (CameraStart(0.55, 200.0, 55.0), CameraStart(0.55, 235.0, 60.0), CameraStart(0.55, 165.0, 50.0))
