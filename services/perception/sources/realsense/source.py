"""Frames from an Intel RealSense camera: BGR colour, depth aligned to it (metres), device intrinsics."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.services.perception.depth import depth_in_metres
from laif.services.perception.sources.base import (
    Frame,
    LiveSource,
    SourceContext,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.realsense.config import RealSenseSourceConfig


def import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise SettingsError(
            "setting perception.source.type = 'realsense' needs the pyrealsense2 package "
            f"(pip install pyrealsense2): {exc}"
        ) from None
    return rs


class RealSenseSource(LiveSource):
    """See :class:`RealSenseSourceConfig`."""

    def __init__(self, config: RealSenseSourceConfig) -> None:
        super().__init__()
        self.config = config
        self._pipeline: Any = None

    def connect(self, context: SourceContext) -> None:
        rs = import_pyrealsense2()
        self.context = context
        c = self.config
        pipeline = rs.pipeline()
        config = rs.config()
        if c.serial:
            config.enable_device(c.serial)
        config.enable_stream(rs.stream.color, c.width, c.height, rs.format.bgr8, c.fps)
        config.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise SettingsError(f"setting perception.source (realsense serial={c.serial!r}, {c.width}x{c.height}"
                                f"@{c.fps}): cannot start the camera: {exc}") from None
        self._pipeline = pipeline
        depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        coeffs = tuple(float(x) for x in list(colour.coeffs)[:5])
        if colour.model != rs.distortion.brown_conrady and any(coeffs):
            context.logger.warning("RealSense colour distortion model %s is not Brown-Conrady: "
                                   "pixels are used as they are", colour.model)
            coeffs = (0.0,) * 5
        device_intrinsics = CameraIntrinsics(
            fx_px=colour.fx, fy_px=colour.fy, cx_px=colour.ppx, cy_px=colour.ppy, width_px=colour.width,
            height_px=colour.height, distortion_k1_k2_p1_p2_k3=coeffs if len(coeffs) == 5 else (0.0,) * 5)
        intrinsics = context.intrinsics or device_intrinsics
        align = rs.align(rs.stream.color)
        host_domains = {rs.timestamp_domain.global_time, rs.timestamp_domain.system_time}
        stamps = StrictlyIncreasingStamps()
        counter = [0]

        def grab() -> Frame | None:
            try:
                frames = pipeline.wait_for_frames(int(c.timeout_s * 1000))
            except RuntimeError as exc:  # timeout: the camera stopped
                raise SettingsError(f"RealSense camera delivered no frame for {c.timeout_s} s: {exc}") from None
            arrival = time.time_ns()
            aligned = align.process(frames)
            colour_frame, depth_frame = aligned.get_color_frame(), aligned.get_depth_frame()
            if not colour_frame or not depth_frame:
                return None
            on_host_clock = frames.get_frame_timestamp_domain() in host_domains  # ms since the epoch
            stamp = int(frames.get_timestamp() * 1e6) if on_host_clock else arrival
            bgr = np.asanyarray(colour_frame.get_data()).copy()
            depth = depth_in_metres(np.asanyarray(depth_frame.get_data()), depth_scale)
            counter[0] += 1
            return Frame(stamps(stamp), bgr, depth, intrinsics, counter[0] - 1, source_name="realsense")

        self.start_grabber(grab, "perception-realsense-grabber", c.timeout_s)

    def release(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None
