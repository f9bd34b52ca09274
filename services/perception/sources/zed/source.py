"""Frames from a ZED camera: rectified left BGR image, depth in metres aligned to it, SDK intrinsics."""

from __future__ import annotations

from typing import Any

import numpy as np

from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.services.perception.sources.base import (
    Frame,
    LiveSource,
    SourceContext,
    SourceEnded,
    StrictlyIncreasingStamps,
)
from laif.services.perception.sources.zed.config import ZedSourceConfig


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
    """See :class:`ZedSourceConfig`."""

    def __init__(self, config: ZedSourceConfig) -> None:
        super().__init__()
        self.config = config
        self._camera: Any = None

    def connect(self, context: SourceContext) -> None:
        sl = import_pyzed()
        self.context = context
        c = self.config
        params = sl.InitParameters()
        params.camera_resolution = getattr(sl.RESOLUTION, c.resolution)
        params.camera_fps = c.fps
        try:
            params.depth_mode = getattr(sl.DEPTH_MODE, c.depth_mode)
        except AttributeError:
            raise SettingsError(
                f"setting perception.source.depth_mode = {c.depth_mode!r}: not an sl.DEPTH_MODE") from None
        params.coordinate_units = sl.UNIT.METER
        if c.svo_path is not None:
            params.set_from_svo_file(str(c.svo_path))
        elif c.serial is not None:
            params.set_from_serial_number(c.serial)
        camera = sl.Camera()
        status = camera.open(params)
        if status != sl.ERROR_CODE.SUCCESS:
            raise SettingsError(f"setting perception.source (zed {c.resolution}, serial={c.serial}, "
                                f"svo={c.svo_path}): cannot open the camera: {status}")
        self._camera = camera
        info = camera.get_camera_information()
        config = getattr(info, "camera_configuration", info)
        left = config.calibration_parameters.left_cam
        size = config.resolution
        intrinsics = context.intrinsics or CameraIntrinsics(
            fx_px=left.fx, fy_px=left.fy, cx_px=left.cx, cy_px=left.cy, width_px=size.width,
            height_px=size.height)  # rectified image: no distortion
        image, depth_mat = sl.Mat(), sl.Mat()
        runtime = sl.RuntimeParameters()
        stamps = StrictlyIncreasingStamps()
        counter = [0]

        def grab() -> Frame | None:
            code = camera.grab(runtime)
            if code == sl.ERROR_CODE.END_OF_SVOFILE_REACHED:
                raise SourceEnded
            if code != sl.ERROR_CODE.SUCCESS:
                return None
            stamp = camera.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds()
            camera.retrieve_image(image, sl.VIEW.LEFT)
            camera.retrieve_measure(depth_mat, sl.MEASURE.DEPTH)
            bgr = np.ascontiguousarray(image.get_data()[:, :, :3])
            depth = np.array(depth_mat.get_data(), dtype=np.float32)  # NaN/inf where there is no depth
            counter[0] += 1
            return Frame(stamps(stamp), bgr, depth, intrinsics, counter[0] - 1, source_name="zed")

        self.start_grabber(grab, "perception-zed-grabber")

    def release(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
