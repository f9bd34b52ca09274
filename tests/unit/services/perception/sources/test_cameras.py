"""The ZED, RealSense and OpenCV sources against fakes of their SDKs, and ``laif perception detect --source``.

The fakes (``tests/fakes/zed.py``, ``tests/fakes/realsense.py``,
``tests/fakes/opencv.py``) record every call, serve a scripted scene at the
camera's rate with the camera's timestamps, and pull and put back the cable.
The tests check what the sources make of it: the intrinsics are the SDK's
(the colour/left camera's, with the distortion mapped to OpenCV's), the depth
is on the colour pixels (RealSense: ``rs.align`` to colour; ZED: the depth
measure of the left image), the capture stamps are the camera's on the host
clock and strictly increasing, and a pulled cable is waited out, reopened or
reported with an error naming the camera.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fakes import realsense as rsfake
from fakes.opencv import FakeWebcams
from fakes.realsense import FakeRealSense
from fakes.zed import RAW_DISTORTION, FakeZedSDK, default_scene
from laif.common.errors import SettingsError
from laif.common.messages import CameraIntrinsics
from laif.common.reference import ZED2_HD720
from laif.services.perception.camera import fit_intrinsics
from laif.services.perception.sources import (
    Frame,
    OpenCVSourceConfig,
    RealSenseSourceConfig,
    SourceContext,
    ZedSourceConfig,
)
from laif.services.perception.sources.base import CameraReadError, FrameSource
from laif.services.perception.sources.opencv.source import OpenCVSource
from laif.services.perception.sources.realsense.source import RealSenseSource
from laif.services.perception.sources.zed.source import ZedSource
from support.shared import shared_path
from support.waiting import wait_for

VGA = (672, 376)


def take(source: FrameSource, count: int, timeout_s: float = 10.0) -> list[Frame]:
    """The next ``count`` frames of a connected source (fewer if it ends or ``timeout_s`` passes)."""
    stop = threading.Event()
    timer = threading.Timer(timeout_s, stop.set)
    timer.start()
    frames: list[Frame] = []
    try:
        for frame in source.frames(stop):
            frames.append(frame)
            if len(frames) >= count:
                break
    finally:
        timer.cancel()
    return frames


def strictly_increasing(stamps: list[int]) -> bool:
    return all(b > a for a, b in zip(stamps, stamps[1:], strict=False))


# --- ZED ---------------------------------------------------------------------------------------------


def zed_source(sl: FakeZedSDK, **settings: Any) -> ZedSource:
    config = ZedSourceConfig(**{"resolution": "VGA", "fps": 60, **settings})
    return ZedSource(config, sl=sl)


@pytest.mark.parametrize("resolution", ["VGA", "HD720"])
def test_zed_intrinsics_are_the_sdk_rectified_left_camera(resolution: str) -> None:
    sl = FakeZedSDK()
    source = zed_source(sl, resolution=resolution, serial=31234567)
    source.connect(SourceContext())
    try:
        frames = take(source, 2)
    finally:
        source.disconnect()
    width, height = {"VGA": VGA, "HD720": (1280, 720)}[resolution]
    fx, fy, cx, cy = sl.left_intrinsics(width, height)
    expected = CameraIntrinsics(fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, width_px=width, height_px=height)
    assert source.intrinsics == expected and all(f.intrinsics == expected for f in frames)
    # The rectified image has no distortion; the raw calibration's (which has) is not used.
    assert expected.distortion_k1_k2_p1_p2_k3 == (0.0,) * 5 and any(RAW_DISTORTION)
    assert frames[0].bgr is not None and frames[0].bgr.shape == (height, width, 3)
    (opened,) = [args[0] for name, args in sl.calls if name == "Camera.open"]
    assert opened["resolution"] is sl.RESOLUTION[resolution] and opened["fps"] == 60
    assert opened["units"] is sl.UNIT.METER and opened["depth_mode"] is sl.DEPTH_MODE.NEURAL
    assert ("InitParameters.set_from_serial_number", (31234567,)) in sl.calls
    assert sl.names()[-1] == "Camera.close" and source.details()["serial"] == 31234567


def test_zed_configured_intrinsics_override_the_sdk_fitted_to_the_image() -> None:
    source = zed_source(FakeZedSDK())
    source.connect(SourceContext(intrinsics=ZED2_HD720))
    try:
        (frame,) = take(source, 1)
    finally:
        source.disconnect()
    assert frame.intrinsics == fit_intrinsics(ZED2_HD720, *VGA)


def test_zed_depth_is_the_left_depth_measure_in_metres() -> None:
    sl = FakeZedSDK()
    source = zed_source(sl)
    source.connect(SourceContext())
    try:
        frames = take(source, 3)
    finally:
        source.disconnect()
    assert len(frames) == 3
    for frame in frames:
        bgr, depth = default_scene(sl.served[frame.index], *VGA)
        assert frame.bgr is not None and frame.depth_m is not None
        assert np.array_equal(frame.bgr, bgr)
        assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == frame.bgr.shape[:2]
        # Metres (the SDK's default unit is mm), the holes kept as NaN, on the left image's pixels.
        assert np.array_equal(frame.depth_m, depth, equal_nan=True) and np.isnan(frame.depth_m[0, 0])
    assert ("Camera.retrieve_image", (sl.VIEW.LEFT,)) in sl.calls
    assert ("Camera.retrieve_measure", (sl.MEASURE.DEPTH,)) in sl.calls


def test_zed_capture_stamps_are_the_sdk_image_timestamps() -> None:
    sl = FakeZedSDK(latency_s=0.04)
    source = zed_source(sl)
    source.connect(SourceContext())
    try:
        frames, received = [], []
        stop = threading.Event()
        for frame in source.frames(stop):
            frames.append(frame)
            received.append(time.time_ns())
            if len(frames) == 8:
                break
    finally:
        source.disconnect()
    stamps = [f.stamp_ns for f in frames]
    assert strictly_increasing(stamps)
    # TIME_REFERENCE.IMAGE is already on the host clock: the stamp is the capture, not the arrival.
    assert stamps == [sl.capture_ns(sl.served[f.index], 60) for f in frames]
    assert all(r - s >= 0.035e9 for r, s in zip(received, stamps, strict=True))
    assert sl.count("Camera.get_timestamp") >= len(frames)
    assert all(args == (sl.TIME_REFERENCE.IMAGE,) for name, args in sl.calls if name == "Camera.get_timestamp")


def test_zed_stamps_stay_strictly_increasing_when_the_camera_repeats_one() -> None:
    t0 = time.time_ns()
    sl = FakeZedSDK(capture_stamp=lambda index, stamp: t0)  # a camera clock that stands still
    source = zed_source(sl)
    source.connect(SourceContext())
    try:
        frames = take(source, 4)
    finally:
        source.disconnect()
    # Each grabbed frame one nanosecond after the one before (the grabber may drop some on the way).
    assert [f.stamp_ns - t0 for f in frames] == [f.index for f in frames] and frames[0].stamp_ns == t0
    assert strictly_increasing([f.stamp_ns for f in frames])


def test_zed_outage_recovered_by_the_sdk_is_waited_out(caplog: pytest.LogCaptureFixture) -> None:
    sl = FakeZedSDK(recovers_in_grab=True)
    source = zed_source(sl, timeout_s=2.0)
    source.connect(SourceContext())
    try:
        assert len(take(source, 2)) == 2
        with caplog.at_level(logging.INFO, logger="laif.perception.source"):
            sl.unplug()
            assert wait_for(lambda: sl.failed_grabs >= 3)
            replugged = time.time_ns()
            sl.replug()
            after = take(source, 3)
    finally:
        source.disconnect()
    assert len(after) == 3 and after[-1].stamp_ns > replugged
    assert sl.count("Camera.open") == 1 and source.reopens == 0  # the SDK's own recovery: no reopen
    details = source.details()
    assert details["failed_grabs"] >= 3 and details["last_error"] == "CAMERA NOT DETECTED"
    assert "grab failed (CAMERA NOT DETECTED)" in caplog.text and "delivers frames again" in caplog.text


def test_zed_camera_that_does_not_come_back_by_itself_is_reopened(caplog: pytest.LogCaptureFixture) -> None:
    sl = FakeZedSDK(recovers_in_grab=False)
    source = zed_source(sl, timeout_s=0.3, reconnect_s=10.0)
    source.connect(SourceContext())
    try:
        before = take(source, 2)
        with caplog.at_level(logging.INFO, logger="laif.perception.source"):
            sl.unplug()
            assert wait_for(lambda: sl.count("Camera.open") >= 3, timeout_s=5.0)  # reopens that fail while away
            replugged = time.time_ns()
            sl.replug()
            after = take(source, 3)
    finally:
        source.disconnect()
    assert len(before) == 2 and len(after) == 3 and after[-1].stamp_ns > replugged
    assert strictly_increasing([f.stamp_ns for f in before + after])
    assert source.reopens == 1 and sl.count("Camera.close") >= 2  # closed for the reopen, and at the end
    names = sl.names()
    assert names.index("Camera.close") < len(names) - 1  # the close of the reopen came before the last one
    assert "closing and reopening it" in caplog.text and "reopened" in caplog.text
    # The intrinsics are read again from the reopened camera.
    assert sl.count("Camera.get_camera_information") == 2


def test_zed_camera_gone_for_good_is_reported_naming_it() -> None:
    sl = FakeZedSDK(recovers_in_grab=False)
    source = zed_source(sl, timeout_s=0.2, reconnect_s=0.6, serial=31234567)
    source.connect(SourceContext())
    try:
        take(source, 1)
        sl.unplug()
        started = time.monotonic()
        with pytest.raises(CameraReadError) as raised:
            take(source, 100, timeout_s=10.0)
        waited = time.monotonic() - started
    finally:
        source.disconnect()
    message = str(raised.value)
    assert message.startswith("ZED camera (zed VGA@60, serial=31234567) delivered no frame for")
    assert "could not be reopened" in message and "last error: CAMERA NOT DETECTED" in message
    assert 0.7 < waited < 5.0 and sl.count("Camera.open") >= 2


def test_zed_without_reconnect_fails_at_the_timeout() -> None:
    sl = FakeZedSDK(recovers_in_grab=False)
    source = zed_source(sl, timeout_s=0.2, reconnect_s=0.0)
    source.connect(SourceContext())
    try:
        take(source, 1)
        sl.unplug()
        with pytest.raises(CameraReadError, match=r"delivered no frame for 0\.\d s; last error: CAMERA NOT DETECTED"):
            take(source, 100)
    finally:
        source.disconnect()
    assert sl.count("Camera.open") == 1


def test_zed_open_failures_name_the_camera() -> None:
    sl = FakeZedSDK()
    sl.unplug()
    with pytest.raises(
        SettingsError,
        match=r"perception\.source \(zed VGA@60, serial=None\): cannot open the "
        r"camera: CAMERA NOT DETECTED",
    ):
        zed_source(sl).connect(SourceContext())
    sl.replug()
    with pytest.raises(SettingsError, match=r"serial=7\): cannot open the camera: CAMERA NOT DETECTED"):
        zed_source(sl, serial=7).connect(SourceContext())
    with pytest.raises(SettingsError, match="depth_mode = 'DEEP': not an sl.DEPTH_MODE"):
        zed_source(sl, depth_mode="DEEP").connect(SourceContext())


def test_zed_svo_recording_plays_in_real_time_and_ends(tmp_path: Path) -> None:
    sl = FakeZedSDK()
    svo = tmp_path / "run.svo2"
    sl.add_svo(str(svo), 6)
    source = zed_source(sl, svo_path=svo)
    source.connect(SourceContext())
    try:
        frames = take(source, 100)
    finally:
        source.disconnect()
    (opened,) = [args[0] for name, args in sl.calls if name == "Camera.open"]
    assert opened["svo"] == str(svo) and opened["real_time"] is True
    assert 1 <= len(frames) <= 6 and strictly_increasing([f.stamp_ns for f in frames])
    assert sl.served == list(range(6))


# --- RealSense ---------------------------------------------------------------------------------------


def realsense_source(rs: FakeRealSense, **settings: Any) -> RealSenseSource:
    config = RealSenseSourceConfig(**{"width": 640, "height": 480, "fps": 60, **settings})
    return RealSenseSource(config, rs=rs)


def librealsense_projection(points: np.ndarray, i: rsfake.intrinsics) -> np.ndarray:
    """rs2_project_point_to_pixel of librealsense's rsutil.h for the (inverse/modified) Brown-Conrady models."""
    x, y = points[:, 0] / points[:, 2], points[:, 1] / points[:, 2]
    c = i.coeffs
    r2 = x * x + y * y
    f = 1 + c[0] * r2 + c[1] * r2 * r2 + c[4] * r2 * r2 * r2
    x, y = x * f, y * f
    dx = x + 2 * c[2] * x * y + c[3] * (r2 + 2 * x * x)
    dy = y + 2 * c[3] * x * y + c[2] * (r2 + 2 * y * y)
    return np.stack([dx * i.fx + i.ppx, dy * i.fy + i.ppy], axis=1)


def test_realsense_intrinsics_are_the_colour_camera_s() -> None:
    rs = FakeRealSense(
        colour_model=rsfake.distortion.brown_conrady, colour_coeffs=(-0.0553, 0.0645, -0.0005, 0.0006, -0.0208)
    )
    source = realsense_source(rs, serial=rs.serial)
    source.connect(SourceContext())
    try:
        frames = take(source, 2)
    finally:
        source.disconnect()
    colour = rs.intrinsics_of(rsfake.stream.color, 640, 480)
    expected = CameraIntrinsics(
        fx_px=colour.fx,
        fy_px=colour.fy,
        cx_px=colour.ppx,
        cy_px=colour.ppy,
        width_px=640,
        height_px=480,
        distortion_k1_k2_p1_p2_k3=tuple(colour.coeffs),
    )
    assert source.intrinsics == expected and all(f.intrinsics == expected for f in frames)
    assert ("config.enable_device", (rs.serial,)) in rs.calls
    assert ("config.enable_stream", (rsfake.stream.color, 640, 480, rsfake.format.bgr8, 60)) in rs.calls
    assert ("config.enable_stream", (rsfake.stream.depth, 640, 480, rsfake.format.z16, 60)) in rs.calls
    assert ("pipeline_profile.get_stream", (rsfake.stream.color,)) in rs.calls
    assert rs.names()[-1] == "pipeline.stop" and source.details()["serial"] == rs.serial


def test_realsense_inverse_brown_conrady_coefficients_are_kept_as_opencv_s() -> None:
    """The D400 colour cameras report inverse_brown_conrady, which librealsense projects forward: its
    coefficients are OpenCV's (within hundredths of a pixel), not to be dropped."""
    cv2 = pytest.importorskip("cv2")
    coeffs = (-0.0553, 0.0645, -0.0005, 0.0006, -0.0208)
    rs = FakeRealSense(colour_model=rsfake.distortion.inverse_brown_conrady, colour_coeffs=coeffs)
    source = realsense_source(rs)
    source.connect(SourceContext())
    source.disconnect()
    intrinsics = source.intrinsics
    assert intrinsics is not None and intrinsics.distortion_k1_k2_p1_p2_k3 == pytest.approx(coeffs)
    # Rays through the whole image, projected by librealsense and by OpenCV with the source's intrinsics.
    colour = rs.intrinsics_of(rsfake.stream.color, 640, 480)
    u, v = np.meshgrid(np.linspace(0, 639, 17), np.linspace(0, 479, 13))
    rays = np.stack(
        [(u.ravel() - colour.ppx) / colour.fx, (v.ravel() - colour.ppy) / colour.fy, np.ones(u.size)], axis=1
    )
    camera = np.array([[intrinsics.fx_px, 0, intrinsics.cx_px], [0, intrinsics.fy_px, intrinsics.cy_px], [0, 0, 1]])
    opencv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), camera, np.array(coeffs))
    error = np.abs(opencv.reshape(-1, 2) - librealsense_projection(rays, colour)).max()
    dropped = np.abs(
        rays[:, :2] * [colour.fx, colour.fy] + [colour.ppx, colour.ppy] - librealsense_projection(rays, colour)
    ).max()
    assert error < 0.05 and dropped > 2.0, (error, dropped)


def test_realsense_other_distortion_models_are_not_passed_as_brown_conrady(caplog: pytest.LogCaptureFixture) -> None:
    rs = FakeRealSense(colour_model=rsfake.distortion.kannala_brandt4, colour_coeffs=(0.1, 0.01, 0.0, 0.0, 0.0))
    source = realsense_source(rs)
    with caplog.at_level(logging.WARNING, logger="laif.perception.source"):
        source.connect(SourceContext())
    source.disconnect()
    assert source.intrinsics is not None and source.intrinsics.distortion_k1_k2_p1_p2_k3 == (0.0,) * 5
    assert "kannala_brandt4 is not Brown-Conrady" in caplog.text


def test_realsense_configured_intrinsics_override_the_device_fitted_to_the_image() -> None:
    source = realsense_source(FakeRealSense())
    source.connect(SourceContext(intrinsics=ZED2_HD720))
    source.disconnect()
    assert source.intrinsics == fit_intrinsics(ZED2_HD720, 640, 480)


def test_realsense_depth_is_aligned_to_the_colour_image_in_metres() -> None:
    rs = FakeRealSense(depth_scale=0.0001, parallax_px=24)  # 0.1 mm units, as a D405 has
    source = realsense_source(rs)
    source.connect(SourceContext())
    try:
        frames = take(source, 3)
    finally:
        source.disconnect()
    assert ("align", (rsfake.stream.color,)) in rs.calls
    assert rs.count("align.process") >= len(frames) and rs.count("pipeline.wait_for_frames") >= len(frames)
    for frame in frames:
        bgr, depth = rsfake.default_scene(rs.served[frame.index], 640, 480)
        assert frame.bgr is not None and np.array_equal(frame.bgr, bgr)
        assert frame.depth_m is not None and frame.depth_m.shape == (480, 640) and frame.depth_m.dtype == np.float32
        # On the colour pixels (the unaligned depth is shifted by the parallax), in metres with the device's scale.
        assert np.allclose(frame.depth_m, depth, atol=0.5e-4)
        unaligned = rs.depth_sensor_view(depth, 640, 480)
        assert not np.allclose(frame.depth_m, unaligned, atol=0.01, equal_nan=True)
    hole = np.zeros((2, 2), dtype=np.float32) * np.nan
    scene = rsfake.default_scene
    rs2 = FakeRealSense(
        scene=lambda i, w, h: (scene(i, w, h)[0], np.pad(hole, ((0, h - 2), (0, w - 2)), constant_values=0.8))
    )
    source = realsense_source(rs2)
    source.connect(SourceContext())
    try:
        (frame,) = take(source, 1)
    finally:
        source.disconnect()
    assert (
        frame.depth_m is not None
        and np.isnan(frame.depth_m[:2, :2]).all()
        and frame.depth_m[5, 5] == pytest.approx(0.8)
    )


@pytest.mark.parametrize("domain", ["global_time", "system_time", "hardware_clock"])
def test_realsense_capture_stamps_on_the_host_clock(domain: str, caplog: pytest.LogCaptureFixture) -> None:
    rs = FakeRealSense(domain=rsfake.timestamp_domain[domain], latency_s=0.04)
    source = realsense_source(rs)
    with caplog.at_level(logging.WARNING, logger="laif.perception.source"):
        source.connect(SourceContext())
        try:
            frames, received = [], []
            for frame in source.frames(threading.Event()):
                frames.append(frame)
                received.append(time.time_ns())
                if len(frames) == 6:
                    break
        finally:
            source.disconnect()
    stamps = [f.stamp_ns for f in frames]
    assert strictly_increasing(stamps)
    captures = [rs.t0_ns + rs.served[f.index] * int(1e9 / 60) for f in frames]
    if domain == "global_time":  # the camera's capture, translated to the host clock by librealsense (ms)
        assert np.abs(np.subtract(stamps, captures)).max() < 1000
    else:  # the host's arrival (system_time: librealsense's; hardware_clock: the source's own)
        arrivals = np.subtract(stamps, captures)
        assert (arrivals >= 0.039e9).all() and (np.subtract(received, stamps) >= -1000).all()
    assert ("hardware clock" in caplog.text) is (domain == "hardware_clock")
    assert all(args == (rsfake.stream.color,) for name, args in rs.calls if name == "frame.get_frame_timestamp_domain")


def test_realsense_pulled_cable_restarts_the_pipeline(caplog: pytest.LogCaptureFixture) -> None:
    rs = FakeRealSense()
    source = realsense_source(rs, timeout_s=0.2, reconnect_s=10.0)
    source.connect(SourceContext())
    try:
        before = take(source, 2)
        with caplog.at_level(logging.INFO, logger="laif.perception.source"):
            rs.unplug()
            assert wait_for(lambda: rs.count("pipeline.start") >= 3, timeout_s=5.0)  # starts that fail while away
            replugged = time.time_ns()
            rs.replug()
            after = take(source, 3)
    finally:
        source.disconnect()
    assert len(before) == 2 and len(after) == 3 and after[-1].stamp_ns > replugged
    assert strictly_increasing([f.stamp_ns for f in before + after])
    details = source.details()
    assert details["restarts"] == 1 and details["timeouts"] >= 1 and "No device connected" in details["last_error"]
    names = rs.names()
    first_timeout = names.index("pipeline.wait_for_frames", names.index("pipeline.start") + 1)
    assert "pipeline.stop" in names[first_timeout:]  # stopped before it was started again
    assert rs.count("pipeline.stop") == 2  # for the restart, and at the end (not on the stopped pipeline)
    assert "restarting it" in caplog.text and "restarted" in caplog.text and "delivers frames again" in caplog.text


def test_realsense_camera_gone_for_good_is_reported_naming_it() -> None:
    rs = FakeRealSense()
    source = realsense_source(rs, timeout_s=0.2, reconnect_s=0.6, serial=rs.serial)
    source.connect(SourceContext())
    try:
        take(source, 1)
        rs.unplug()
        with pytest.raises(CameraReadError) as raised:
            take(source, 100)
    finally:
        source.disconnect()
    message = str(raised.value)
    assert message.startswith(f"RealSense camera (realsense serial='{rs.serial}', 640x480@60) delivered no frame for")
    assert "could not be restarted" in message and "last error: No device connected" in message


def test_realsense_without_reconnect_fails_at_the_first_timeout() -> None:
    rs = FakeRealSense()
    source = realsense_source(rs, timeout_s=0.2, reconnect_s=0.0)
    source.connect(SourceContext())
    try:
        take(source, 1)
        rs.unplug()
        with pytest.raises(
            CameraReadError, match=r"delivered no frame for 0\.\d s; last error: Frame didn't arrive within 200$"
        ):
            take(source, 100)
    finally:
        source.disconnect()
    assert rs.count("pipeline.start") == 1


def test_realsense_start_failures_name_the_camera() -> None:
    rs = FakeRealSense()
    with pytest.raises(
        SettingsError,
        match=r"perception\.source \(realsense serial='999', 640x480@60\): cannot "
        r"start the camera: No device connected",
    ):
        realsense_source(rs, serial="999").connect(SourceContext())
    with pytest.raises(SettingsError, match="cannot start the camera: Couldn't resolve requests"):
        realsense_source(rs, width=1000).connect(SourceContext())


# --- OpenCV ------------------------------------------------------------------------------------------


def test_opencv_webcam_intrinsics_fitted_to_its_frames_and_a_stall_reported() -> None:
    pytest.importorskip("cv2")
    webcams = FakeWebcams({0: [(640, 480), (1280, 720)]}, fps=60)
    source = OpenCVSource(
        OpenCVSourceConfig(device=0, width=1280, height=720, read_timeout_s=0.3), video_capture=webcams.VideoCapture
    )
    source.connect(SourceContext())
    try:
        frames = take(source, 3)
        assert len(frames) == 3 and frames[0].bgr is not None and frames[0].bgr.shape == (720, 1280, 3)
        assert all(f.intrinsics == ZED2_HD720 and f.depth_m is None for f in frames)
        assert strictly_increasing([f.stamp_ns for f in frames])
        webcams.unplug()
        with pytest.raises(CameraReadError, match=r"OpenCV camera 0 delivered no frame for 0\.3 s"):
            take(source, 100)
    finally:
        source.disconnect()
    assert ("set", (0, 38, 1)) in webcams.calls  # CAP_PROP_BUFFERSIZE 1: the newest frame
    assert webcams.calls[-1] == ("release", (0,))
    missing = OpenCVSource(OpenCVSourceConfig(device=3), video_capture=webcams.VideoCapture)
    with pytest.raises(SettingsError, match="perception.source.device = 3: OpenCV cannot open the camera"):
        missing.connect(SourceContext())
    assert webcams.calls[-1] == ("release", (3,))


# --- laif perception detect --source -----------------------------------------------------------------


def laif(*argv: str) -> int:
    from laif.cli import main

    return main(["perception", "detect", *argv])


@pytest.mark.parametrize(
    "argv", [["--source", "kinect"], [], ["clip.mp4", "--source", "zed"], ["--source", "zed", "--frames", "0"]]
)
def test_detect_arguments_are_checked(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as raised:
        laif(*argv)
    assert raised.value.code == 2
    assert "laif perception detect" in capsys.readouterr().err


def test_detect_source_arguments_become_source_settings() -> None:
    from laif.services.perception.main import live_source_argument, live_source_config
    from laif.services.perception.settings import PerceptionSettings

    defaults = PerceptionSettings()
    assert live_source_argument("opencv") == ("opencv", "0")
    assert live_source_config(*live_source_argument("opencv:2"), defaults).device == 2
    assert live_source_config("opencv", "rtsp://cam/stream", defaults).device == "rtsp://cam/stream"
    assert live_source_config("zed", "31234567", defaults).serial == 31234567
    assert live_source_config("zed", "run.svo2", defaults).svo_path == Path("run.svo2")
    assert live_source_config("realsense", "0134", defaults) == RealSenseSourceConfig(serial="0134")
    # The settings' [source] of that type supplies the rest.
    configured = PerceptionSettings(source={"type": "zed", "resolution": "VGA", "serial": 5})
    assert live_source_config("zed", "", configured) == configured.source
    assert live_source_config("zed", "6", configured) == ZedSourceConfig(resolution="VGA", serial=6)
    assert live_source_config("realsense", "", configured) == RealSenseSourceConfig()


def one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("laif perception")]
    assert len(lines) == 1, lines
    return lines[0]


def test_detect_reports_a_missing_camera_in_one_line_naming_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cv2 = pytest.importorskip("cv2")
    monkeypatch.setattr(cv2, "VideoCapture", FakeWebcams({0: [(640, 480)]}).VideoCapture)
    assert laif("--source", "opencv:7") == 1
    assert one_error_line(capsys) == (
        "laif perception: error: --source opencv:7: setting perception.source.device = 7: OpenCV cannot open the camera"
    )
    sl = FakeZedSDK()
    sl.install(monkeypatch)
    sl.unplug()
    assert laif("--source", "zed") == 1
    assert one_error_line(capsys) == (
        "laif perception: error: --source zed: setting perception.source "
        "(zed HD720@30, serial=None): cannot open the camera: CAMERA NOT DETECTED"
    )
    FakeRealSense().install(monkeypatch)
    assert laif("--source", "realsense:999") == 1
    assert one_error_line(capsys) == (
        "laif perception: error: --source realsense:999: setting perception.source "
        "(realsense serial='999', 1280x720@30): cannot start the camera: "
        "No device connected"
    )
    monkeypatch.setitem(sys.modules, "pyzed.sl", None)  # no ZED SDK
    assert laif("--source", "zed:31234567") == 1
    assert one_error_line(capsys).startswith(
        "laif perception: error: --source zed:31234567: setting perception.source.type = 'zed' needs pyzed"
    )


# With the hand model: the pipeline runs on the fakes' frames, a hand photo put into the camera's image.

MODELS = shared_path("LAIF_MODELS", "models")
MEDIA = shared_path("LAIF_MEDIA", "media")
needs_hand_model = pytest.mark.skipif(
    not ((MODELS / "hand_landmarker.task").is_file() and (MEDIA / "hand_thumb_up.jpg").is_file()),
    reason=f"hand model or media missing under {MODELS} / {MEDIA}",
)


def hand_scene(depth_m: float | None) -> Any:
    """The hand photo scaled into the middle of a grey image of the camera's size, at a constant depth."""
    cv2 = pytest.importorskip("cv2")
    photo = cv2.imread(str(MEDIA / "hand_thumb_up.jpg"))

    def scene(index: int, width: int, height: int) -> Any:
        scale = min(width / photo.shape[1], height / photo.shape[0])
        w, h = int(photo.shape[1] * scale), int(photo.shape[0] * scale)
        image = np.full((height, width, 3), 128, dtype=np.uint8)
        x0, y0 = (width - w) // 2, (height - h) // 2
        image[y0 : y0 + h, x0 : x0 + w] = cv2.resize(photo, (w, h), interpolation=cv2.INTER_AREA)
        if depth_m is None:
            return image
        return image, np.full((height, width), depth_m, dtype=np.float32)

    return scene


def run_detect(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, *argv: str, settings: str = ""
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    pytest.importorskip("mediapipe")
    monkeypatch.setenv("LAIF_MODELS", str(MODELS))
    config = tmp_path / "perception.toml"
    config.write_text(settings + "[occluders]\nenabled = false\n")
    assert laif(*argv, "--json", "--config", str(config)) == 0
    first, *rest = map(json.loads, capsys.readouterr().out.splitlines())
    return first, rest


def assert_sees_the_hand(records: list[dict[str, Any]], intrinsics: CameraIntrinsics, depth_m: float | None) -> None:
    assert len(records) == 3 and all("intrinsics" not in r for r in records)
    for record in records:
        assert record["hand_detected"], record
        if depth_m is None:
            assert record["depth_m"] is None and record["point_camera_m"] is None
            continue
        u, v = record["pixel_uv_px"]
        assert record["depth_m"] == pytest.approx(depth_m)
        assert record["point_camera_m"] == pytest.approx(
            [
                (u - intrinsics.cx_px) / intrinsics.fx_px * depth_m,
                (v - intrinsics.cy_px) / intrinsics.fy_px * depth_m,
                depth_m,
            ],
            abs=1e-6,
        )


@needs_hand_model
def test_detect_on_a_zed_prints_its_intrinsics_then_the_fingertips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    sl = FakeZedSDK(scene=hand_scene(0.6))
    sl.install(monkeypatch)
    first, records = run_detect(
        tmp_path,
        capsys,
        monkeypatch,
        "--source",
        "zed:31234567",
        "--frames",
        "3",
        settings='[source]\ntype = "zed"\nresolution = "VGA"\nfps = 15\n',
    )
    fx, fy, cx, cy = sl.left_intrinsics(*VGA)
    intrinsics = CameraIntrinsics(fx_px=fx, fy_px=fy, cx_px=cx, cy_px=cy, width_px=VGA[0], height_px=VGA[1])
    assert first == {"source": "zed", "intrinsics": intrinsics.model_dump(mode="json")}
    assert_sees_the_hand(records, intrinsics, 0.6)
    (opened,) = [args[0] for name, args in sl.calls if name == "Camera.open"]
    assert opened["resolution"] is sl.RESOLUTION.VGA and opened["fps"] == 15 and opened["serial"] == 31234567
    assert sl.names()[-1] == "Camera.close"


@needs_hand_model
def test_detect_on_a_realsense_prints_its_intrinsics_then_the_fingertips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    coeffs = (-0.0553, 0.0645, -0.0005, 0.0006, -0.0208)
    rs = FakeRealSense(scene=hand_scene(0.55), colour_coeffs=coeffs)
    rs.install(monkeypatch)
    first, records = run_detect(
        tmp_path,
        capsys,
        monkeypatch,
        "--source",
        "realsense",
        "--frames",
        "3",
        settings='[source]\ntype = "realsense"\nwidth = 640\nheight = 480\nfps = 15\n',
    )
    colour = rs.intrinsics_of(rsfake.stream.color, 640, 480)
    intrinsics = CameraIntrinsics(
        fx_px=colour.fx,
        fy_px=colour.fy,
        cx_px=colour.ppx,
        cy_px=colour.ppy,
        width_px=640,
        height_px=480,
        distortion_k1_k2_p1_p2_k3=coeffs,
    )
    assert first == {"source": "realsense", "intrinsics": intrinsics.model_dump(mode="json")}
    assert_sees_the_hand(records, intrinsics, 0.55)
    assert ("align", (rsfake.stream.color,)) in rs.calls and rs.names()[-1] == "pipeline.stop"


@needs_hand_model
def test_detect_on_a_webcam_prints_the_fitted_intrinsics_then_the_fingertips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cv2 = pytest.importorskip("cv2")
    webcams = FakeWebcams({0: [(640, 480)]}, fps=15, scene=hand_scene(None))
    monkeypatch.setattr(cv2, "VideoCapture", webcams.VideoCapture)
    first, records = run_detect(tmp_path, capsys, monkeypatch, "--source", "opencv:0", "--frames", "3")
    intrinsics = fit_intrinsics(ZED2_HD720, 640, 480)
    assert first == {"source": "opencv:0", "intrinsics": intrinsics.model_dump(mode="json")}
    assert_sees_the_hand(records, intrinsics, None)
    assert webcams.calls[-1] == ("release", (0,))


def test_detect_text_output_names_the_intrinsics() -> None:
    from laif.services.perception.main import format_intrinsics, intrinsics_record

    frame = Frame(1, None, None, ZED2_HD720, source_name="zed")
    assert format_intrinsics(intrinsics_record(frame)) == (
        "intrinsics (zed): 1280x720 px, fx 533.895 fy 534.070 cx 632.690 cy 379.632, distortion k1 k2 p1 p2 k3 "
        "(-0.0489421, 0.0208547, 0.000261529, -0.000580449, -0.00836067)"
    )


def test_fakes_refuse_what_the_sdks_refuse() -> None:
    """The fakes are strict where the SDKs are, so a source that misuses them fails here too."""
    rs = FakeRealSense()
    pipe = rs.pipeline()
    with pytest.raises(RuntimeError, match="before start"):
        pipe.wait_for_frames(100)
    with pytest.raises(RuntimeError, match="stop\\(\\) cannot be called before start"):
        pipe.stop()
    pipe.start(rs.config())
    with pytest.raises(RuntimeError, match="start\\(\\) cannot be called before stop"):
        pipe.start(rs.config())
    pipe.stop()
    sl = FakeZedSDK()
    camera = sl.Camera()
    assert camera.grab() is sl.ERROR_CODE.CAMERA_NOT_INITIALIZED
    assert camera.retrieve_image(sl.Mat(), sl.VIEW.LEFT) is sl.ERROR_CODE.INVALID_FUNCTION_CALL
    params = sl.InitParameters()
    assert params.coordinate_units is sl.UNIT.MILLIMETER  # the SDK's default: the source must ask for metres
    assert camera.open(params) is sl.ERROR_CODE.SUCCESS and camera.grab() is sl.ERROR_CODE.SUCCESS
    mat = sl.Mat()
    camera.retrieve_measure(mat, sl.MEASURE.DEPTH)
    assert np.nanmax(mat.get_data()) == pytest.approx(800.0)  # millimetres
