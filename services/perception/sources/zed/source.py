"""Frames from a ZED camera: rectified left BGR image, depth in metres aligned to it, SDK intrinsics.

The capture stamp is the SDK's ``TIME_REFERENCE.IMAGE`` timestamp, which the
SDK already gives on the host clock (ns since the epoch), forced strictly
increasing. A live camera that stops delivering is reopened (see
:class:`ZedSourceConfig`). The SDK module is ``pyzed.sl`` unless one is given
(the tests give ``FakeZedSDK`` of ``tests/fakes/zed.py``).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.services.perception.sources.base import (
    CameraReadError,
    Frame,
    LiveSource,
    SourceContext,
    SourceEnded,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.zed.config import ZedSourceConfig

#: Pause between two failed opens of a camera that went away.
REOPEN_INTERVAL_S = 0.5


def import_pyzed() -> Any:
    try:
        import pyzed.sl as sl
    except ImportError as exc:
        raise SettingsError(
            "setting perception.source.type = 'zed' needs pyzed, which comes with the Stereolabs ZED SDK "
            "(it is not on PyPI: install the SDK, then run its get_python_api.py in this environment): "
            f"{exc}"
        ) from None
    return sl


class ZedSource(LiveSource):
    """See :class:`ZedSourceConfig`. ``sl`` is the SDK module (default: ``import pyzed.sl``)."""

    def __init__(self, config: ZedSourceConfig, sl: Any = None) -> None:
        super().__init__()
        self.config = config
        self._sl = sl
        self._camera: Any = None
        self._params: Any = None
        #: The intrinsics the frames carry (None before connect).
        self.intrinsics: CameraIntrinsics | None = None
        self.serial: int | None = None
        self.failed_grabs = 0
        self.reopens = 0
        self.last_error: str | None = None

    def connect(self, context: SourceContext) -> None:
        sl = self._sl = self._sl or import_pyzed()
        self.context = context
        c = self.config
        params = sl.InitParameters()
        params.camera_resolution = getattr(sl.RESOLUTION, c.resolution)
        params.camera_fps = c.fps
        try:
            params.depth_mode = getattr(sl.DEPTH_MODE, c.depth_mode)
        except AttributeError:
            raise SettingsError(
                f"setting perception.source.depth_mode = {c.depth_mode!r}: not an sl.DEPTH_MODE"
            ) from None
        params.coordinate_units = sl.UNIT.METER  # the SDK's default is millimetres
        if c.svo_path is not None:
            params.set_from_svo_file(str(c.svo_path))
            params.svo_real_time_mode = True  # at the recorded rate, the newest frame kept: as the live camera
        elif c.serial is not None:
            params.set_from_serial_number(c.serial)
        self._params = params
        camera = sl.Camera()
        status = camera.open(params)
        if status != sl.ERROR_CODE.SUCCESS:
            raise SettingsError(f"setting perception.source ({c.describe()}): cannot open the camera: {status}")
        self._camera = camera
        self.intrinsics = self._read_intrinsics()
        self.start_grabber(self._grabber_function(), "perception-zed-grabber", c.timeout_s)

    def _read_intrinsics(self) -> CameraIntrinsics:
        """The rectified left camera's intrinsics (no distortion), unless ``perception.intrinsics`` is set."""
        info = self._camera.get_camera_information()
        self.serial = getattr(info, "serial_number", None)
        configuration = getattr(info, "camera_configuration", info)  # SDK 3.x and later nest it
        left = configuration.calibration_parameters.left_cam  # rectified: the raw ones are *_raw
        width, height = int(left.image_size.width), int(left.image_size.height)
        if self.context.intrinsics is not None:
            return self.context.intrinsics_for(width, height)
        return CameraIntrinsics(
            fx_px=float(left.fx),
            fy_px=float(left.fy),
            cx_px=float(left.cx),
            cy_px=float(left.cy),
            width_px=width,
            height_px=height,
        )

    def _grabber_function(self) -> Any:
        sl, c, camera, logger = self._sl, self.config, self._camera, self.context.logger
        image, depth_mat = sl.Mat(), sl.Mat()
        runtime = sl.RuntimeParameters()
        stamps = StrictlyIncreasingStamps()
        live = c.svo_path is None
        state: dict[str, Any] = {
            "index": 0,
            "last_frame": time.monotonic(),
            "opened": time.monotonic(),
            "is_open": True,
            "next_open": 0.0,
            "outage": None,
        }

        def give_up_if_late(now: float) -> None:
            waited = now - state["last_frame"]
            if not live or waited > c.timeout_s + c.reconnect_s:
                reopening = f" and could not be reopened ({self.reopens} reopens)" if live and c.reconnect_s else ""
                raise CameraReadError(
                    f"ZED camera ({c.describe()}) delivered no frame for {waited:.1f} s"
                    f"{reopening}; last error: {self.last_error}"
                )

        def reopen(now: float) -> bool:
            give_up_if_late(now)
            if now < state["next_open"]:
                time.sleep(min(0.05, state["next_open"] - now))
                return False
            status = camera.open(self._params)
            if status != sl.ERROR_CODE.SUCCESS:
                self.last_error = str(status)
                state["next_open"] = now + REOPEN_INTERVAL_S
                return False
            state.update(is_open=True, opened=time.monotonic())
            self.reopens += 1
            previous, self.intrinsics = self.intrinsics, self._read_intrinsics()
            if previous is not None and self.intrinsics != previous:
                logger.warning("ZED camera (%s) reopened with other intrinsics: %s", c.describe(), self.intrinsics)
            logger.info("ZED camera (%s) reopened", c.describe())
            return True

        def failed(now: float, error: str) -> None:
            """A grab without a frame: wait for the SDK to recover, then close the camera for a reopen."""
            self.failed_grabs += 1
            self.last_error = error
            if state["outage"] is None:
                state["outage"] = now
                logger.warning("ZED camera (%s): grab failed (%s); waiting for it to recover", c.describe(), error)
            if now - max(state["last_frame"], state["opened"]) > c.timeout_s:
                if c.reconnect_s == 0 or not live:
                    give_up_if_late(now)  # raises: nothing to reopen, or reopening is off
                logger.warning(
                    "ZED camera (%s) delivered no frame for %.1f s: closing and reopening it", c.describe(), c.timeout_s
                )
                camera.close()
                state.update(is_open=False, next_open=now)
            else:
                time.sleep(0.005)  # in case the SDK returns at once

        def grab() -> Frame | None:
            if not state["is_open"] and not reopen(time.monotonic()):
                return None
            code = camera.grab(runtime)
            if code == sl.ERROR_CODE.END_OF_SVOFILE_REACHED:
                raise SourceEnded
            if code != sl.ERROR_CODE.SUCCESS:
                failed(time.monotonic(), str(code))
                return None
            stamp = camera.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds()
            for retrieved in (
                camera.retrieve_image(image, sl.VIEW.LEFT),
                camera.retrieve_measure(depth_mat, sl.MEASURE.DEPTH),
            ):
                if retrieved != sl.ERROR_CODE.SUCCESS:
                    failed(time.monotonic(), f"retrieve: {retrieved}")
                    return None
            now = time.monotonic()
            if state["outage"] is not None:
                logger.info("ZED camera (%s) delivers frames again after %.1f s", c.describe(), now - state["outage"])
                state["outage"] = None
            state["last_frame"] = now
            bgr = np.ascontiguousarray(image.get_data()[:, :, :3])  # BGRA -> BGR, a copy (the Mat is reused)
            depth = np.array(depth_mat.get_data(), dtype=np.float32)  # NaN/inf where there is no depth
            intrinsics = self.intrinsics
            assert intrinsics is not None
            state["index"] += 1
            return Frame(stamps(stamp), bgr, depth, intrinsics, state["index"] - 1, source_name="zed")

        return grab

    def release(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def details(self) -> dict[str, Any]:
        return {
            **super().details(),
            "serial": self.serial,
            "failed_grabs": self.failed_grabs,
            "reopens": self.reopens,
            "last_error": self.last_error,
        }
