"""The reference cell of SPEC section 2: the values that the services' defaults, the simulated scene,
the offline simulations, the benchmarks and the tests all share, defined once."""

from __future__ import annotations

from laif.common.messages import CameraIntrinsics

# ZED 2 left camera at HD720 (factory calibration), the default of every source without its own calibration.
ZED2_HD720 = CameraIntrinsics(
    fx_px=533.895, fy_px=534.07, cx_px=632.69, cy_px=379.6325, width_px=1280, height_px=720,
    distortion_k1_k2_p1_p2_k3=(-0.0489421, 0.0208547, 0.000261529, -0.000580449, -0.00836067),
)

# Pivot p_c of the camera motion and centre of the demonstrated path on the table (robot base frame, m).
PIVOT_M = (0.27, 0.15, 0.0)
