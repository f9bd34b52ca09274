"""The reference cell's ZED 2 camera and exact observations of world points through it."""

from __future__ import annotations

import numpy as np

from laif.common.covariance import project
from laif.common.messages import CameraNoise, FingertipObservation
from laif.common.reference import ZED2_HD720_PINHOLE

#: The ZED 2 at HD720 as the tests image it: a pinhole, so projecting a point and back-projecting it is exact.
ZED2 = ZED2_HD720_PINHOLE


def observation_of(
    point: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    stamp_ns: int,
    camera: str = "camera",
    seq: int = 0,
    depth_offset_m: float = 0.0,
    with_camera_point: bool = False,
    noise: CameraNoise | None = None,
) -> FingertipObservation:
    """The ZED 2's exact observation of the world ``point`` (3,) from a camera pose.

    Parameters
    ----------
    point : (3,) fingertip in the world (robot base) frame, m.
    position, rotation : (3,) camera position and (3, 3) world-from-camera rotation.
    depth_offset_m : an error added to the measured depth.
    with_camera_point : also give the back-projected point, as perception does when the depth is valid.
    noise : the camera's identified noise the observation carries (None: none).
    """
    point_c = rotation.T @ (np.asarray(point) - position)
    u, v = project(point_c, ZED2)
    return FingertipObservation(
        stamp_ns=stamp_ns,
        frame_id=camera,
        camera=camera,
        seq=seq,
        hand_detected=True,
        hand_score=0.9,
        pixel_uv_px=(float(u), float(v)),
        depth_m=float(point_c[2] + depth_offset_m),
        point_camera_m=tuple(point_c) if with_camera_point else None,
        intrinsics=ZED2,
        noise=noise,
    )
