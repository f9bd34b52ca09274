"""Frames from an Intel RealSense camera: BGR colour, depth aligned to it (metres), device intrinsics.

The depth is aligned to the colour image with ``rs.align(rs.stream.color)``,
so it carries the colour camera's intrinsics. The capture stamp is the colour
frame's timestamp when librealsense gives it on the host clock (the
``global_time`` domain, the default of the D400 series, or ``system_time``),
else the host's arrival time, forced strictly increasing. A camera that
stops delivering is restarted (see :class:`RealSenseSourceConfig`). The SDK
module is ``pyrealsense2`` unless one is given (the tests give
``FakeRealSense`` of ``tests/fakes/realsense.py``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.services.perception.depth import depth_in_metres
from laif.services.perception.sources.base import (
    CameraReadError,
    Frame,
    LiveSource,
    SourceContext,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.realsense.config import RealSenseSourceConfig

#: Pause between two failed starts of a camera that went away.
RESTART_INTERVAL_S = 0.5
#: Distortion models whose five coefficients are the forward (undistorted -> distorted) Brown-Conrady
#: k1 k2 p1 p2 k3 that OpenCV uses: ``brown_conrady`` exactly; ``inverse_brown_conrady`` (what the D400
#: colour cameras report) and ``modified_brown_conrady`` are projected by librealsense's
#: rs2_project_point_to_pixel with the tangential terms on the radially distorted point, which differs from
#: OpenCV's by the product of the radial and tangential terms (hundredths of a pixel).
FORWARD_BROWN_CONRADY = ("brown_conrady", "inverse_brown_conrady", "modified_brown_conrady")


def import_pyrealsense2() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise SettingsError(
            "setting perception.source.type = 'realsense' needs the pyrealsense2 package "
            f"(pip install pyrealsense2): {exc}"
        ) from None
    return rs


def model_name(model: Any) -> str:
    """``rs.distortion.inverse_brown_conrady`` -> ``"inverse_brown_conrady"`` (pybind11 and Python enums)."""
    return str(getattr(model, "name", model)).rpartition(".")[2]


class RealSenseSource(LiveSource):
    """See :class:`RealSenseSourceConfig`. ``rs`` is the SDK module (default: ``import pyrealsense2``)."""

    def __init__(self, config: RealSenseSourceConfig, rs: Any = None) -> None:
        super().__init__()
        self.config = config
        self._rs = rs
        self._pipeline: Any = None
        self._running = False
        #: The intrinsics the frames carry (None before connect).
        self.intrinsics: CameraIntrinsics | None = None
        self.depth_scale = 0.001
        self.serial: str | None = None
        self.timeouts = 0
        self.restarts = 0
        self.last_error: str | None = None

    def connect(self, context: SourceContext) -> None:
        rs = self._rs = self._rs or import_pyrealsense2()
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
            raise SettingsError(f"setting perception.source ({c.describe()}): cannot start the camera: {exc}") from None
        self._pipeline, self._running = pipeline, True
        self._read_profile(profile)
        self.start_grabber(self._grabber_function(config), "perception-realsense-grabber", c.timeout_s)

    def _read_profile(self, profile: Any) -> None:
        """The depth scale and the colour camera's intrinsics (the aligned depth's too) of a started pipeline."""
        rs, logger = self._rs, self.context.logger
        device = profile.get_device()
        self.depth_scale = float(device.first_depth_sensor().get_depth_scale())
        try:
            self.serial = str(device.get_info(rs.camera_info.serial_number))
        except (RuntimeError, AttributeError):
            self.serial = self.config.serial
        colour = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        coeffs = tuple(float(x) for x in list(colour.coeffs)[:5])
        coeffs = coeffs + (0.0,) * (5 - len(coeffs))
        if model_name(colour.model) not in FORWARD_BROWN_CONRADY and any(coeffs):
            logger.warning(
                "RealSense colour distortion model %s is not Brown-Conrady: pixels are used as they are",
                model_name(colour.model),
            )
            coeffs = (0.0,) * 5
        device_intrinsics = CameraIntrinsics(
            fx_px=float(colour.fx),
            fy_px=float(colour.fy),
            cx_px=float(colour.ppx),
            cy_px=float(colour.ppy),
            width_px=int(colour.width),
            height_px=int(colour.height),
            distortion_k1_k2_p1_p2_k3=coeffs,
        )
        if self.context.intrinsics is not None:  # perception.intrinsics overrides, fitted to the image
            device_intrinsics = self.context.intrinsics_for(device_intrinsics.width_px, device_intrinsics.height_px)
        if self.intrinsics is not None and device_intrinsics != self.intrinsics:
            logger.warning(
                "RealSense camera (%s) restarted with other intrinsics: %s", self.config.describe(), device_intrinsics
            )
        self.intrinsics = device_intrinsics

    def _grabber_function(self, config: Any) -> Any:
        rs, c, pipeline, logger = self._rs, self.config, self._pipeline, self.context.logger
        align = rs.align(rs.stream.color)  # the depth on the colour image's pixels
        host_domains = {rs.timestamp_domain.global_time, rs.timestamp_domain.system_time}
        stamps = StrictlyIncreasingStamps()
        state: dict[str, Any] = {
            "index": 0,
            "last_frame": time.monotonic(),
            "next_start": 0.0,
            "outage": None,
            "warned_clock": False,
        }

        def give_up_if_late(now: float, at_once: bool = False) -> None:
            waited = now - state["last_frame"]
            if at_once or waited > c.timeout_s + c.reconnect_s:
                restarting = f" and could not be restarted ({self.restarts} restarts)" if c.reconnect_s else ""
                raise CameraReadError(
                    f"RealSense camera ({c.describe()}) delivered no frame for {waited:.1f} s"
                    f"{restarting}; last error: {self.last_error}"
                )

        def restart(now: float) -> bool:
            give_up_if_late(now)
            if now < state["next_start"]:
                time.sleep(min(0.05, state["next_start"] - now))
                return False
            try:
                profile = pipeline.start(config)
            except RuntimeError as exc:
                self.last_error = str(exc)
                state["next_start"] = now + RESTART_INTERVAL_S
                return False
            self._running = True
            self.restarts += 1
            self._read_profile(profile)
            logger.info("RealSense camera (%s) restarted", c.describe())
            return True

        def grab() -> Frame | None:
            if not self._running and not restart(time.monotonic()):
                return None
            try:
                frames = pipeline.wait_for_frames(int(c.timeout_s * 1000))
            except RuntimeError as exc:  # "Frame didn't arrive within ...": the camera stopped
                now = time.monotonic()
                self.timeouts += 1
                self.last_error = str(exc)
                if state["outage"] is None:
                    state["outage"] = now
                give_up_if_late(now, at_once=c.reconnect_s == 0)
                logger.warning(
                    "RealSense camera (%s) delivered no frame for %.1f s (%s): restarting it",
                    c.describe(),
                    c.timeout_s,
                    exc,
                )
                self._stop_pipeline()
                state["next_start"] = now
                return None
            arrival = time.time_ns()
            aligned = align.process(frames)
            colour_frame, depth_frame = aligned.get_color_frame(), aligned.get_depth_frame()
            if not colour_frame or not depth_frame:
                return None
            now = time.monotonic()
            if state["outage"] is not None:
                logger.info(
                    "RealSense camera (%s) delivers frames again after %.1f s", c.describe(), now - state["outage"]
                )
                state["outage"] = None
            state["last_frame"] = now
            if colour_frame.get_frame_timestamp_domain() in host_domains:  # ms since the epoch, host clock
                stamp = round(colour_frame.get_timestamp() * 1e6)
            else:  # the camera's own clock: the arrival is the best host time there is
                stamp = arrival
                if not state["warned_clock"]:
                    state["warned_clock"] = True
                    logger.warning(
                        "RealSense camera (%s) stamps frames on its hardware clock (global time off): "
                        "capture stamps are the host's arrival times",
                        c.describe(),
                    )
            bgr = np.asanyarray(colour_frame.get_data()).copy()
            depth = depth_in_metres(np.asanyarray(depth_frame.get_data()), self.depth_scale)
            intrinsics = self.intrinsics
            assert intrinsics is not None
            state["index"] += 1
            return Frame(stamps(stamp), bgr, depth, intrinsics, state["index"] - 1, source_name="realsense")

        return grab

    def _stop_pipeline(self) -> None:
        if self._running:
            self._running = False
            try:
                self._pipeline.stop()
            except RuntimeError as exc:  # the device is gone already
                self.context.logger.debug("RealSense pipeline stop: %s", exc)

    def release(self) -> None:
        if self._pipeline is not None:
            self._stop_pipeline()
            self._pipeline = None

    def details(self) -> dict[str, Any]:
        return {
            **super().details(),
            "serial": self.serial,
            "timeouts": self.timeouts,
            "restarts": self.restarts,
            "last_error": self.last_error,
        }
