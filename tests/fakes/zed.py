"""A fake of the ZED SDK's Python module ``pyzed.sl`` for tests without a camera (like the ur_rtde fake).

:class:`FakeZedSDK` is a module object with the part of ``pyzed.sl`` that
:mod:`laif.services.perception.sources.zed.source` calls (``Camera``, ``InitParameters``, ``RuntimeParameters``,
``Mat``, ``Timestamp`` and the enums), backed by one simulated camera:

- it records every call (``calls``, :meth:`FakeZedSDK.count`);
- it serves frames of a scripted scene, ``scene(index, width, height) ->
  (bgr, depth_m)``: the left rectified image as BGRA and the depth measure in
  the same (left) image frame, in the ``coordinate_units`` the camera was
  opened with (the SDK's default is millimetres);
- it paces frames at the camera's rate like a live camera (frame ``i`` is
  captured at ``t0_ns + i / fps`` on the host clock, which is what
  ``get_timestamp(TIME_REFERENCE.IMAGE)`` returns, and delivered
  ``latency_s`` later; a slow reader skips frames);
- it reports the calibration of the opened resolution: the rectified left
  camera without distortion in ``calibration_parameters``, the raw one with
  the ZED 2's distortion in ``calibration_parameters_raw``;
- :meth:`FakeZedSDK.unplug` / :meth:`FakeZedSDK.replug` simulate a cable
  pulled and put back: ``grab`` returns ``CAMERA_NOT_DETECTED`` while the
  camera is away, and after the replug either recovers by itself
  (``recovers_in_grab``, as the SDK's own recovery does) or only once the
  camera is closed and opened again; ``open`` fails while it is away.

Put it where the source imports it (``sys.modules["pyzed.sl"]``, see
:meth:`FakeZedSDK.install`) or give it to ``ZedSource(config, sl=fake)``.
"""

from __future__ import annotations

import enum
import functools
import sys
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fakes.scripted import Scene, ScriptedCamera, moving_square

#: Image sizes of the ZED 2's resolutions.
RESOLUTION_SIZES = {"HD2K": (2208, 1242), "HD1080": (1920, 1080), "HD720": (1280, 720), "VGA": (672, 376)}
#: The rectified left camera of a ZED 2 at HD720 (fx, fy, cx, cy); other resolutions are scaled from it.
LEFT_HD720 = (528.43, 528.59, 641.37, 363.71)
#: The raw (unrectified) left camera's distortion, k1 k2 p1 p2 k3 (the SDK's ``disto`` has 12 entries).
RAW_DISTORTION = (-0.0489421, 0.0208547, 0.000261529, -0.000580449, -0.00836067)


default_scene: Scene = functools.partial(moving_square, hole=True)
"""The default scene: a moving square, and a depth hole in the top-left corner."""


class _Named(enum.Enum):
    def __str__(self) -> str:  # pyzed prints its enums as the SDK's toString(): words, not identifiers
        return self.name.replace("_", " ")


class ERROR_CODE(_Named):  # the SDK's names
    CAMERA_REBOOTING = -1
    SUCCESS = 0
    FAILURE = 1
    NO_GPU_COMPATIBLE = 2
    NOT_ENOUGH_GPU_MEMORY = 3
    CAMERA_NOT_DETECTED = 4
    INVALID_RESOLUTION = 7
    INVALID_SVO_FILE = 11
    END_OF_SVOFILE_REACHED = 15
    CAMERA_NOT_INITIALIZED = 18
    INVALID_FUNCTION_CALL = 20


class RESOLUTION(_Named):
    HD2K = 0
    HD1080 = 1
    HD720 = 3
    VGA = 6
    AUTO = 8


class DEPTH_MODE(_Named):
    NONE = 0
    PERFORMANCE = 1
    QUALITY = 2
    ULTRA = 3
    NEURAL = 4
    NEURAL_PLUS = 5


class UNIT(_Named):
    MILLIMETER = 0
    CENTIMETER = 1
    METER = 2


class VIEW(_Named):
    LEFT = 0
    RIGHT = 1
    LEFT_GRAY = 2
    LEFT_UNRECTIFIED = 4
    DEPTH = 9


class MEASURE(_Named):
    DISPARITY = 0
    DEPTH = 1
    CONFIDENCE = 2
    XYZ = 3


class TIME_REFERENCE(_Named):
    IMAGE = 0
    CURRENT = 1


UNIT_SCALE = {UNIT.MILLIMETER: 1000.0, UNIT.CENTIMETER: 100.0, UNIT.METER: 1.0}


class Timestamp:
    def __init__(self, ns: int) -> None:
        self._ns = int(ns)

    def get_nanoseconds(self) -> int:
        return self._ns

    def get_microseconds(self) -> int:
        return self._ns // 1000

    def get_milliseconds(self) -> int:
        return self._ns // 1_000_000

    def get_seconds(self) -> int:
        return self._ns // 1_000_000_000


class Resolution:
    def __init__(self, width: int = 0, height: int = 0) -> None:
        self.width, self.height = width, height


class CameraParameters:
    def __init__(
        self, fx: float, fy: float, cx: float, cy: float, size: Resolution, distortion: tuple[float, ...] = ()
    ) -> None:
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy
        self.image_size = size
        self.disto = np.zeros(12)
        self.disto[: len(distortion)] = distortion


class CalibrationParameters:
    def __init__(self, left: CameraParameters, right: CameraParameters, baseline_mm: float) -> None:
        self.left_cam, self.right_cam = left, right
        self._baseline = baseline_mm

    def get_camera_baseline(self) -> float:
        return self._baseline


class CameraConfiguration:
    def __init__(
        self, resolution: Resolution, fps: float, rectified: CalibrationParameters, raw: CalibrationParameters
    ) -> None:
        self.resolution, self.fps = resolution, fps
        self.calibration_parameters, self.calibration_parameters_raw = rectified, raw


class CameraInformation:
    def __init__(self, serial: int, configuration: CameraConfiguration) -> None:
        self.serial_number = serial
        self.camera_model = "ZED 2"
        self.camera_configuration = configuration


class RuntimeParameters:
    def __init__(self) -> None:
        self.enable_depth = True
        self.confidence_threshold = 95


class Mat:
    """Holds what ``retrieve_image`` / ``retrieve_measure`` put in; ``get_data()`` is a view, as in pyzed."""

    def __init__(self) -> None:
        self._data: NDArray[Any] | None = None

    def get_data(self) -> NDArray[Any]:
        assert self._data is not None, "Mat read before anything was retrieved into it"
        return self._data

    def get_width(self) -> int:
        return 0 if self._data is None else int(self._data.shape[1])

    def get_height(self) -> int:
        return 0 if self._data is None else int(self._data.shape[0])


class InitParameters:
    """The SDK's defaults (HD720 at 30 fps, millimetres, live camera)."""

    def __init__(self, sdk: FakeZedSDK) -> None:
        self._sdk = sdk
        self.camera_resolution = RESOLUTION.HD720
        self.camera_fps = 30
        self.depth_mode = DEPTH_MODE.NEURAL
        self.coordinate_units = UNIT.MILLIMETER
        self.svo_path: str | None = None
        self.svo_real_time_mode = False
        self.serial_number: int | None = None

    def set_from_svo_file(self, path: str) -> None:
        self._sdk.record("InitParameters.set_from_svo_file", path)
        self.svo_path = str(path)

    def set_from_serial_number(self, serial: int) -> None:
        self._sdk.record("InitParameters.set_from_serial_number", serial)
        self.serial_number = int(serial)


class Camera:
    def __init__(self, sdk: FakeZedSDK) -> None:
        self._sdk = sdk
        self._params: InitParameters | None = None
        self._generation = -1
        self._last_index = -1
        self._grabbed: int | None = None
        self._size = (0, 0)
        self._opened_ns = 0

    # --- connection ---------------------------------------------------------------------------------

    def open(self, params: InitParameters) -> ERROR_CODE:
        sdk = self._sdk
        sdk.record(
            "Camera.open",
            {
                "resolution": params.camera_resolution,
                "fps": params.camera_fps,
                "depth_mode": params.depth_mode,
                "units": params.coordinate_units,
                "serial": params.serial_number,
                "svo": params.svo_path,
                "real_time": params.svo_real_time_mode,
            },
        )
        with sdk.lock:
            if params.svo_path is not None and params.svo_path not in sdk.svo_files:
                return ERROR_CODE.INVALID_SVO_FILE
            if params.svo_path is None:
                if not sdk.plugged:
                    return ERROR_CODE.CAMERA_NOT_DETECTED
                if params.serial_number is not None and params.serial_number != sdk.serial:
                    return ERROR_CODE.CAMERA_NOT_DETECTED
            if params.camera_resolution.name not in RESOLUTION_SIZES:
                return ERROR_CODE.INVALID_RESOLUTION
            self._params = params
            self._generation = sdk.generation
            self._size = RESOLUTION_SIZES[params.camera_resolution.name]
            self._last_index = -1
            self._grabbed = None
            self._opened_ns = time.time_ns()
            sdk.opened += 1
        return ERROR_CODE.SUCCESS

    def is_opened(self) -> bool:
        return self._params is not None

    def close(self) -> None:
        self._sdk.record("Camera.close")
        self._params = None
        self._grabbed = None

    # --- frames ---------------------------------------------------------------------------------------

    def grab(self, runtime: RuntimeParameters | None = None) -> ERROR_CODE:
        sdk = self._sdk
        sdk.record("Camera.grab")
        params = self._params
        if params is None:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        if params.svo_path is not None:
            index = self._last_index + 1
            if index >= sdk.svo_files[params.svo_path]:
                return ERROR_CODE.END_OF_SVOFILE_REACHED
            if params.svo_real_time_mode:  # played at the recorded rate, as if live
                delay_ns = self._opened_ns + index * int(1e9 / params.camera_fps) - time.time_ns()
                if delay_ns > 0:
                    time.sleep(delay_ns * 1e-9)
            self._serve(index)
            return ERROR_CODE.SUCCESS
        with sdk.lock:
            away = not sdk.plugged or (self._generation != sdk.generation and not sdk.recovers_in_grab)
            if not away:
                self._generation = sdk.generation
        if away:
            time.sleep(sdk.grab_fail_s)  # the SDK tries to reach the camera before it gives up
            sdk.failed_grabs += 1
            return ERROR_CODE.CAMERA_NOT_DETECTED
        period_ns = int(1e9 / params.camera_fps)
        latency_ns = int(sdk.latency_s * 1e9)
        # The newest frame already delivered, else the next one (a slow reader skips frames).
        newest = (time.time_ns() - sdk.t0_ns - latency_ns) // period_ns
        # Nothing is captured while the cable is out: the first frame after a replug is captured after it.
        index = max(self._last_index + 1, newest, -(-(sdk.plugged_since_ns - sdk.t0_ns) // period_ns))
        delay_ns = sdk.t0_ns + index * period_ns + latency_ns - time.time_ns()
        if delay_ns > 0:
            time.sleep(delay_ns * 1e-9)
        self._serve(index)
        return ERROR_CODE.SUCCESS

    def _serve(self, index: int) -> None:
        self._last_index = index
        self._grabbed = index
        self._sdk.served.append(index)

    def retrieve_image(self, mat: Mat, view: VIEW = VIEW.LEFT, *args: Any) -> ERROR_CODE:
        self._sdk.record("Camera.retrieve_image", view)
        if self._grabbed is None:
            return ERROR_CODE.INVALID_FUNCTION_CALL
        bgr, _ = self._sdk.scene_frame(self._grabbed, *self._size)
        if view not in (VIEW.LEFT, VIEW.RIGHT, VIEW.LEFT_UNRECTIFIED):
            return ERROR_CODE.FAILURE
        bgra = np.empty((*bgr.shape[:2], 4), dtype=np.uint8)
        bgra[:, :, :3] = bgr
        bgra[:, :, 3] = 255
        if view is not VIEW.LEFT:
            bgra[:, :, 3] = 0  # not the left rectified image: marked, so a test sees the wrong view
        mat._data = bgra
        return ERROR_CODE.SUCCESS

    def retrieve_measure(self, mat: Mat, measure: MEASURE = MEASURE.DEPTH, *args: Any) -> ERROR_CODE:
        self._sdk.record("Camera.retrieve_measure", measure)
        if self._grabbed is None or self._params is None:
            return ERROR_CODE.INVALID_FUNCTION_CALL
        if measure is not MEASURE.DEPTH or self._params.depth_mode is DEPTH_MODE.NONE:
            return ERROR_CODE.FAILURE
        _, depth_m = self._sdk.scene_frame(self._grabbed, *self._size)
        mat._data = (depth_m * np.float32(UNIT_SCALE[self._params.coordinate_units])).astype(np.float32)
        return ERROR_CODE.SUCCESS

    def get_timestamp(self, reference: TIME_REFERENCE) -> Timestamp:
        sdk = self._sdk
        sdk.record("Camera.get_timestamp", reference)
        if reference is TIME_REFERENCE.CURRENT:
            return Timestamp(time.time_ns())
        if self._grabbed is None or self._params is None:
            return Timestamp(0)
        return Timestamp(sdk.capture_ns(self._grabbed, self._params.camera_fps))

    def get_camera_information(self, *args: Any) -> CameraInformation:
        sdk = self._sdk
        sdk.record("Camera.get_camera_information")
        width, height = self._size
        fx, fy, cx, cy = sdk.left_intrinsics(width, height)
        size = Resolution(width, height)

        def calibration(distortion: tuple[float, ...]) -> CalibrationParameters:
            left = CameraParameters(fx, fy, cx, cy, size, distortion)
            right = CameraParameters(fx, fy, cx, cy, size, distortion)
            return CalibrationParameters(left, right, 120.0)

        fps = self._params.camera_fps if self._params is not None else 0
        return CameraInformation(
            sdk.serial, CameraConfiguration(size, fps, calibration(()), calibration(RAW_DISTORTION))
        )


class FakeZedSDK(types.ModuleType, ScriptedCamera):
    """A ``pyzed.sl`` module with one simulated camera (see the module's docstring)."""

    ERROR_CODE = ERROR_CODE
    RESOLUTION = RESOLUTION
    DEPTH_MODE = DEPTH_MODE
    UNIT = UNIT
    VIEW = VIEW
    MEASURE = MEASURE
    TIME_REFERENCE = TIME_REFERENCE
    Timestamp = Timestamp
    Resolution = Resolution
    RuntimeParameters = RuntimeParameters
    Mat = Mat

    def __init__(
        self,
        scene: Scene = default_scene,
        serial: int = 31234567,
        latency_s: float = 0.03,
        t0_ns: int | None = None,
        left_hd720: tuple[float, float, float, float] = LEFT_HD720,
        recovers_in_grab: bool = True,
        grab_fail_s: float = 0.02,
        capture_stamp: Callable[[int, int], int] | None = None,
    ) -> None:
        """``capture_stamp(index, default_ns) -> ns`` scripts the IMAGE timestamps (e.g. a clock step)."""
        super().__init__("pyzed.sl", "fake ZED SDK (tests/fakes/zed.py)")
        ScriptedCamera.__init__(self, scene)
        self.serial = serial
        self.latency_s = latency_s
        self.t0_ns = time.time_ns() if t0_ns is None else t0_ns
        self.left_hd720 = left_hd720
        self.recovers_in_grab = recovers_in_grab
        self.grab_fail_s = grab_fail_s
        self.capture_stamp = capture_stamp
        self.svo_files: dict[str, int] = {}
        self.opened = 0
        self.failed_grabs = 0

    # --- the SDK's factories (bound to this camera) ---------------------------------------------------

    def Camera(self) -> Camera:  # the SDK's name
        self.record("Camera")
        return Camera(self)

    def InitParameters(self) -> InitParameters:
        return InitParameters(self)

    # --- the test's side ------------------------------------------------------------------------------

    def install(self, monkeypatch: Any) -> None:
        """Put this fake where ``import pyzed.sl`` finds it, through pytest's ``monkeypatch`` (undone after the
        test)."""
        package = types.ModuleType("pyzed")
        package.sl = self  # type: ignore[attr-defined]
        monkeypatch.setitem(sys.modules, "pyzed", package)
        monkeypatch.setitem(sys.modules, "pyzed.sl", self)

    def add_svo(self, path: str, frames: int) -> None:
        """An SVO recording of ``frames`` frames of the scene that ``set_from_svo_file(path)`` opens."""
        self.svo_files[str(path)] = frames

    def left_intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """The rectified left camera at ``width`` x ``height`` (scaled from the HD720 calibration)."""
        sx, sy = width / 1280, height / 720
        fx, fy, cx, cy = self.left_hd720
        return fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5

    def capture_ns(self, index: int, fps: float) -> int:
        """The host-clock capture time of frame ``index`` (what TIME_REFERENCE.IMAGE reports)."""
        stamp = self.t0_ns + index * int(1e9 / fps)
        return stamp if self.capture_stamp is None else int(self.capture_stamp(index, stamp))
