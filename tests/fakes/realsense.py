"""A fake of ``pyrealsense2`` for tests without a camera (like the ur_rtde fake).

:class:`FakeRealSense` is a module object with the part of ``pyrealsense2``
that :mod:`laif.services.perception.sources.realsense.source` calls (``pipeline``, ``config``, ``align``, frames,
profiles, intrinsics and the enums), backed by one simulated D400 camera:

- it records every call (``calls``, :meth:`FakeRealSense.count`);
- it serves framesets of a scripted scene, ``scene(index, width, height) ->
  (bgr, depth_m)`` with the depth in the *colour* camera's frame: the depth
  frame of ``wait_for_frames`` is the depth sensor's own view (the colour
  view shifted by ``parallax_px`` columns, holes where the sensors do not
  overlap), in ``z16`` units of ``depth_scale`` metres; only
  ``align(stream.color).process(frames)`` gives the depth on the colour
  pixels;
- the colour and depth intrinsics are the calibration scaled to the
  requested resolution (``colour_model`` / ``colour_coeffs`` set the colour
  camera's distortion model and coefficients);
- it paces frames at the requested rate (frame ``i`` captured at
  ``t0_ns + i / fps`` on the host clock, delivered ``latency_s`` later) and
  stamps them in the ``domain`` chosen: ``global_time`` (the capture on the
  host clock, ms since the epoch), ``system_time`` (the host's arrival time)
  or ``hardware_clock`` (the camera's own clock, ms since it booted);
- :meth:`FakeRealSense.unplug` / :meth:`FakeRealSense.replug` simulate a
  pulled cable: ``wait_for_frames`` times out (``RuntimeError: Frame didn't
  arrive within ...``, after the timeout it was given) and ``start`` fails
  with ``No device connected``; after the replug a running pipeline stays
  dead, as librealsense's does, until it is stopped and started again.

Put it where the source imports it (:meth:`FakeRealSense.install`) or give
it to ``RealSenseSource(config, rs=fake)``.
"""

from __future__ import annotations

import enum
import sys
import time
import types
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fakes.scripted import Scene, ScriptedCamera, moving_square

#: A D435's colour camera at 1280x720 (fx, fy, ppx, ppy), other resolutions scaled from it.
COLOUR_1280 = (912.41, 911.37, 648.92, 362.27)
#: Its depth camera at 1280x720.
DEPTH_1280 = (641.25, 641.25, 639.51, 357.92)
#: What a D400 streams (colour and depth).
SUPPORTED = {(1920, 1080), (1280, 720), (848, 480), (640, 480), (640, 360), (424, 240)}


default_scene: Scene = moving_square
"""The default scene: a moving square (holes come from the depth sensor's parallax)."""


class stream(enum.Enum):  # the SDK's names
    any = 0
    depth = 1
    color = 2
    infrared = 3


class format(enum.Enum):  # the SDK's name (as rs.format)
    any = 0
    z16 = 1
    rgb8 = 5
    bgr8 = 6


class distortion(enum.Enum):
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    ftheta = 3
    brown_conrady = 4
    kannala_brandt4 = 5


class timestamp_domain(enum.Enum):
    hardware_clock = 0
    system_time = 1
    global_time = 2


class camera_info(enum.Enum):
    name = 0
    serial_number = 1
    firmware_version = 3


class intrinsics:
    def __init__(
        self,
        width: int,
        height: int,
        fx: float,
        fy: float,
        ppx: float,
        ppy: float,
        model: distortion = distortion.none,
        coeffs: Sequence[float] = (0.0,) * 5,
    ) -> None:
        self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = width, height, fx, fy, ppx, ppy
        self.model = model
        self.coeffs = [float(c) for c in coeffs]

    def __repr__(self) -> str:
        return (
            f"[ {self.width}x{self.height}  p[{self.ppx} {self.ppy}]  f[{self.fx} {self.fy}]  {self.model.name}  "
            f"{self.coeffs} ]"
        )


def _scaled(calibration: tuple[float, float, float, float], width: int, height: int) -> tuple[float, ...]:
    """A 1280x720 calibration at another resolution: scaled by the height ratio, the sides cropped (or padded)
    to the width, as the D400's 4:3 modes are."""
    s = height / 720
    fx, fy, cx, cy = calibration
    crop = (1280 * s - width) / 2
    return fx * s, fy * s, (cx + 0.5) * s - 0.5 - crop, (cy + 0.5) * s - 0.5


class frame:
    def __init__(self, sdk: FakeRealSense, kind: stream, data: NDArray[Any], number: int, stamp_ms: float) -> None:
        self._sdk, self._kind, self._data, self._number, self._stamp_ms = sdk, kind, data, number, stamp_ms

    def __bool__(self) -> bool:
        return True

    def get_data(self) -> NDArray[Any]:
        self._sdk.record("frame.get_data", self._kind)
        return self._data

    def get_timestamp(self) -> float:
        self._sdk.record("frame.get_timestamp", self._kind)
        return self._stamp_ms

    def get_frame_timestamp_domain(self) -> timestamp_domain:
        self._sdk.record("frame.get_frame_timestamp_domain", self._kind)
        return self._sdk.domain

    @property
    def timestamp(self) -> float:
        return self.get_timestamp()

    @property
    def frame_timestamp_domain(self) -> timestamp_domain:
        return self.get_frame_timestamp_domain()

    def get_frame_number(self) -> int:
        return self._number

    def get_width(self) -> int:
        return int(self._data.shape[1])

    def get_height(self) -> int:
        return int(self._data.shape[0])


class composite_frame(frame):
    def __init__(
        self,
        sdk: FakeRealSense,
        colour: frame | None,
        depth: frame | None,
        number: int,
        stamp_ms: float,
        aligned: bool = False,
    ) -> None:
        super().__init__(sdk, stream.any, np.zeros(0), number, stamp_ms)
        self._colour, self._depth = colour, depth
        #: True for the output of align(stream.color) (the test's view; not in pyrealsense2).
        self.aligned = aligned

    def get_color_frame(self) -> frame | None:
        return self._colour

    def get_depth_frame(self) -> frame | None:
        return self._depth

    def size(self) -> int:
        return int(self._colour is not None) + int(self._depth is not None)


class video_stream_profile:
    def __init__(self, kind: stream, fmt: format, fps: int, value: intrinsics) -> None:
        self._kind, self._format, self._fps, self._intrinsics = kind, fmt, fps, value

    def as_video_stream_profile(self) -> video_stream_profile:
        return self

    def get_intrinsics(self) -> intrinsics:
        return self._intrinsics

    def stream_type(self) -> stream:
        return self._kind

    def format(self) -> format:
        return self._format

    def fps(self) -> int:
        return self._fps

    def width(self) -> int:
        return self._intrinsics.width

    def height(self) -> int:
        return self._intrinsics.height


class depth_sensor:
    def __init__(self, sdk: FakeRealSense) -> None:
        self._sdk = sdk

    def get_depth_scale(self) -> float:
        self._sdk.record("depth_sensor.get_depth_scale")
        return self._sdk.depth_scale


class device:
    def __init__(self, sdk: FakeRealSense) -> None:
        self._sdk = sdk

    def first_depth_sensor(self) -> depth_sensor:
        return depth_sensor(self._sdk)

    def get_info(self, info: camera_info) -> str:
        return {
            camera_info.name: "Intel RealSense D435 (fake)",
            camera_info.serial_number: self._sdk.serial,
            camera_info.firmware_version: "5.16.0.1",
        }[info]


class pipeline_profile:
    def __init__(self, sdk: FakeRealSense, streams: dict[stream, video_stream_profile]) -> None:
        self._sdk, self._streams = sdk, streams

    def get_device(self) -> device:
        return device(self._sdk)

    def get_stream(self, kind: stream) -> video_stream_profile:
        self._sdk.record("pipeline_profile.get_stream", kind)
        if kind not in self._streams:
            raise RuntimeError(f"Profile does not contain the requested stream: {kind.name}")
        return self._streams[kind]

    def get_streams(self) -> list[video_stream_profile]:
        return list(self._streams.values())


class config:
    def __init__(self, sdk: FakeRealSense) -> None:
        self._sdk = sdk
        self.serial: str | None = None
        self.streams: dict[stream, tuple[int, int, format, int]] = {}

    def enable_device(self, serial: str) -> None:
        self._sdk.record("config.enable_device", serial)
        self.serial = serial

    def enable_stream(self, kind: stream, width: int, height: int, fmt: format, fps: int) -> None:
        self._sdk.record("config.enable_stream", kind, width, height, fmt, fps)
        self.streams[kind] = (width, height, fmt, fps)


class align:
    def __init__(self, sdk: FakeRealSense, align_to: stream) -> None:
        sdk.record("align", align_to)
        self._sdk, self._to = sdk, align_to

    def process(self, frames: composite_frame) -> composite_frame:
        sdk = self._sdk
        sdk.record("align.process", self._to)
        if self._to is not stream.color:
            raise NotImplementedError("the fake aligns to the colour stream only")
        colour, number = frames.get_color_frame(), frames.get_frame_number()
        assert colour is not None
        _, depth_m = sdk.scene_frame(number, colour.get_width(), colour.get_height())
        raw = sdk.to_z16(depth_m)
        depth = frame(sdk, stream.depth, raw, number, frames.get_timestamp())
        return composite_frame(sdk, colour, depth, number, frames.get_timestamp(), aligned=True)


class pipeline:
    def __init__(self, sdk: FakeRealSense, *args: Any) -> None:
        sdk.record("pipeline")
        self._sdk = sdk
        self._started: dict[stream, tuple[int, int, format, int]] | None = None
        self._generation = -1
        self._last_index = -1

    def start(self, cfg: config | None = None) -> pipeline_profile:
        sdk = self._sdk
        sdk.record("pipeline.start")
        if self._started is not None:
            raise RuntimeError("start() cannot be called before stop()")
        requested = (
            dict(cfg.streams)
            if cfg is not None
            else {stream.color: (1280, 720, format.bgr8, 30), stream.depth: (1280, 720, format.z16, 30)}
        )
        with sdk.lock:
            if not sdk.plugged or (cfg is not None and cfg.serial not in (None, sdk.serial)):
                raise RuntimeError("No device connected")
            for kind, (width, height, fmt, fps) in requested.items():
                allowed = {stream.color: (format.bgr8, format.rgb8), stream.depth: (format.z16,)}.get(kind, ())
                if (width, height) not in SUPPORTED or fmt not in allowed or fps not in (6, 15, 30, 60):
                    raise RuntimeError("Couldn't resolve requests")
            self._started = requested
            self._generation = sdk.generation
            self._last_index = -1
            sdk.starts += 1
        profiles = {
            kind: video_stream_profile(kind, fmt, fps, sdk.intrinsics_of(kind, width, height))
            for kind, (width, height, fmt, fps) in requested.items()
        }
        return pipeline_profile(sdk, profiles)

    def stop(self) -> None:
        self._sdk.record("pipeline.stop")
        if self._started is None:
            raise RuntimeError("stop() cannot be called before start()")
        self._started = None

    def wait_for_frames(self, timeout_ms: int = 5000) -> composite_frame:
        sdk = self._sdk
        sdk.record("pipeline.wait_for_frames", timeout_ms)
        started = self._started
        if started is None:
            raise RuntimeError("wait_for_frames cannot be called before start()")
        with sdk.lock:
            dead = not sdk.plugged or self._generation != sdk.generation
        if dead:
            time.sleep(min(timeout_ms / 1000.0, sdk.max_timeout_sleep_s))
            sdk.timeouts += 1
            raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
        width, height, _, fps = started[stream.color]
        period_ns = int(1e9 / fps)
        latency_ns = int(sdk.latency_s * 1e9)
        newest = (time.time_ns() - sdk.t0_ns - latency_ns) // period_ns
        # Nothing is captured while the cable is out: the first frame after a replug is captured after it.
        index = max(self._last_index + 1, newest, -(-(sdk.plugged_since_ns - sdk.t0_ns) // period_ns))
        delay_ns = sdk.t0_ns + index * period_ns + latency_ns - time.time_ns()
        if delay_ns > 0:
            time.sleep(delay_ns * 1e-9)
        self._last_index = index
        sdk.served.append(index)
        capture_ns = sdk.t0_ns + index * period_ns
        stamp_ms = sdk.stamp_ms(capture_ns, time.time_ns())
        bgr, depth_m = sdk.scene_frame(index, width, height)
        colour = frame(sdk, stream.color, bgr.copy(), index, stamp_ms)
        depth_w, depth_h, _, _ = started.get(stream.depth, (width, height, None, fps))
        unaligned = sdk.to_z16(sdk.depth_sensor_view(depth_m, depth_w, depth_h))
        depth = frame(sdk, stream.depth, unaligned, index, stamp_ms)
        return composite_frame(sdk, colour, depth if stream.depth in started else None, index, stamp_ms)

    def get_active_profile(self) -> Any:
        raise NotImplementedError


class FakeRealSense(types.ModuleType, ScriptedCamera):
    """A ``pyrealsense2`` module with one simulated camera (see the module's docstring)."""

    stream = stream
    format = format
    distortion = distortion
    timestamp_domain = timestamp_domain
    camera_info = camera_info
    intrinsics = intrinsics
    frame = frame
    composite_frame = composite_frame

    def __init__(
        self,
        scene: Scene = default_scene,
        serial: str = "013422060123",
        depth_scale: float = 0.001,
        domain: timestamp_domain = timestamp_domain.global_time,
        latency_s: float = 0.03,
        t0_ns: int | None = None,
        boot_ns: int | None = None,
        parallax_px: int = 24,
        colour_model: distortion = distortion.inverse_brown_conrady,
        colour_coeffs: Sequence[float] = (0.0,) * 5,
        colour_1280: tuple[float, float, float, float] = COLOUR_1280,
        max_timeout_sleep_s: float = 10.0,
    ) -> None:
        super().__init__("pyrealsense2", "fake pyrealsense2 (tests/fakes/realsense.py)")
        ScriptedCamera.__init__(self, scene)
        self.serial = serial
        self.depth_scale = depth_scale
        self.domain = domain
        self.latency_s = latency_s
        self.t0_ns = time.time_ns() if t0_ns is None else t0_ns
        #: When the camera's hardware clock was zero (host ns); hardware_clock stamps count from it.
        self.boot_ns = self.t0_ns - 123_456_789_000 if boot_ns is None else boot_ns
        self.parallax_px = parallax_px
        self.colour_model = colour_model
        self.colour_coeffs = tuple(colour_coeffs)
        self.colour_1280 = colour_1280
        self.max_timeout_sleep_s = max_timeout_sleep_s
        self.starts = 0
        self.timeouts = 0

    # --- the SDK's factories (bound to this camera) ---------------------------------------------------

    def pipeline(self, *args: Any) -> pipeline:
        return pipeline(self, *args)

    def config(self) -> config:
        self.record("config")
        return config(self)

    def align(self, align_to: stream) -> align:
        return align(self, align_to)

    # --- the test's side ------------------------------------------------------------------------------

    def install(self, monkeypatch: Any) -> None:
        """Put this fake where ``import pyrealsense2`` finds it, through pytest's ``monkeypatch``."""
        monkeypatch.setitem(sys.modules, "pyrealsense2", self)

    def intrinsics_of(self, kind: stream, width: int, height: int) -> intrinsics:
        if kind is stream.color:
            return intrinsics(
                width, height, *_scaled(self.colour_1280, width, height), self.colour_model, self.colour_coeffs
            )
        return intrinsics(width, height, *_scaled(DEPTH_1280, width, height), distortion.brown_conrady)

    def stamp_ms(self, capture_ns: int, arrival_ns: int) -> float:
        """A frame's ``get_timestamp()`` in the fake's domain."""
        if self.domain is timestamp_domain.global_time:
            return capture_ns / 1e6
        if self.domain is timestamp_domain.system_time:
            return arrival_ns / 1e6
        return (capture_ns - self.boot_ns) / 1e6

    def to_z16(self, depth_m: NDArray[np.float32]) -> NDArray[np.uint16]:
        """Metres (NaN holes) as the camera's 16-bit units of ``depth_scale`` (0 = no depth)."""
        raw = np.where(np.isfinite(depth_m), np.round(depth_m / self.depth_scale), 0.0)
        return np.clip(raw, 0, 65535).astype(np.uint16)

    def depth_sensor_view(self, depth_m: NDArray[np.float32], width: int, height: int) -> NDArray[np.float32]:
        """The depth as the depth sensor sees it: shifted by the parallax, holes where the colour camera has no
        view, at the depth stream's size (nearest pixel)."""
        shifted = np.full_like(depth_m, np.nan)
        p = self.parallax_px
        shifted[:, p:] = depth_m[:, : depth_m.shape[1] - p] if p else depth_m
        rows = np.arange(height) * depth_m.shape[0] // height
        cols = np.arange(width) * depth_m.shape[1] // width
        return shifted[rows][:, cols]
