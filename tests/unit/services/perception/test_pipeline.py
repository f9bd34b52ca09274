"""Perception without the image models: depth window, occlusion rule, pipeline, settings, errors, the sim camera.

The tests that need MediaPipe, ultralytics and the real media are in
``tests/integration/services/perception/test_models.py``.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from laif.common.errors import ModelFileError, SettingsError
from laif.common.messages import (
    CompressedImage,
    FingertipObservation,
)
from laif.common.occlusion import Box, is_occluded
from laif.common.reference import ZED2_HD720
from laif.common.service import load_settings
from laif.services.perception.camera import fit_intrinsics, undistort_pixels
from laif.services.perception.depth import DepthSettings, depth_in_metres, robust_depth
from laif.services.perception.detections import (
    Detection,
    DetectionSet,
    Region,
    crop_around,
    full_frame,
    join_crop,
    with_depths,
)
from laif.services.perception.hands import HandCandidate, HandDetector, HandSelector, HandSettings
from laif.services.perception.occluders import CropSchedule, InlineOccluders, OccluderDetector, OccluderSettings
from laif.services.perception.pipeline import FramePipeline
from laif.services.perception.settings import PerceptionSettings
from laif.services.perception.sources import Frame, SimulatedDetection, SourceContext
from support.camera import ZED2

DEPTH = DepthSettings()


# --- robust depth window ---------------------------------------------------------------------------------


def test_depth_window_ignores_holes_and_spikes() -> None:
    depth = np.full((50, 60), 0.8, dtype=np.float32)
    depth[18:23, 28:33] = np.array(
        [
            [np.nan, 0.0, 0.8, np.inf, 0.79],
            [0.81, 55.0, 0.8, 0.8, np.nan],
            [0.8, 0.8, 0.05, 0.8, 0.82],
            [np.nan, 0.8, 0.8, 9.0, 0.8],
            [0.8, -1.0, 0.8, 0.8, 0.8],
        ],
        dtype=np.float32,
    )
    # The centre pixel itself is a spike (0.05 m, below min_m); holes are NaN, 0, inf; 9 m is a spike above
    # the others but in range: the median still reads the surface.
    assert robust_depth(depth, 30.0, 20.0, DEPTH) == pytest.approx(0.8)
    assert robust_depth(depth, 30.4, 19.6, DEPTH) == pytest.approx(0.8)  # rounds to the same pixel


def test_depth_window_reports_missing_rather_than_inventing() -> None:
    depth = np.full((40, 40), np.nan, dtype=np.float32)
    assert robust_depth(depth, 20, 20, DEPTH) is None  # all holes
    depth[20, 20] = 0.7  # one valid pixel out of 25 is below min_valid_fraction
    assert robust_depth(depth, 20, 20, DEPTH) is None
    depth[18:21, 18:23] = 0.7  # 15 of 25 valid
    assert robust_depth(depth, 20, 20, DEPTH) == pytest.approx(0.7)
    assert robust_depth(depth, -3, 20, DEPTH) is None  # outside the image
    assert robust_depth(depth, 20, 40.2, DEPTH) is None
    assert robust_depth(None, 20, 20, DEPTH) is None  # no depth image
    assert robust_depth(depth, float("nan"), 20, DEPTH) is None


def test_depth_window_is_clipped_at_the_border_and_settings_are_checked() -> None:
    depth = np.full((10, 10), 1.5, dtype=np.float32)
    assert robust_depth(depth, 0, 0, DEPTH) == pytest.approx(1.5)
    assert robust_depth(depth, 9, 9, DepthSettings(window_px=9)) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="odd"):
        DepthSettings(window_px=4)
    with pytest.raises(ValueError, match="max_m"):
        DepthSettings(min_m=2.0, max_m=1.0)


def test_millimetre_depth_images_become_metres_with_holes() -> None:
    depth = depth_in_metres(np.array([[0, 600], [1250, 65535]], dtype=np.uint16))
    assert math.isnan(depth[0, 0])
    assert depth[0, 1] == pytest.approx(0.6) and depth[1, 0] == pytest.approx(1.25)
    assert robust_depth(depth, 1, 1, DepthSettings(window_px=1)) is None  # 65.5 m: out of range


# --- occlusion rule --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("u", "v", "depth", "boxes", "expected"),
    [
        (50, 50, 0.9, [Box(40, 40, 60, 60, 0.5)], True),  # inside, behind the object
        (50, 50, 0.4, [Box(40, 40, 60, 60, 0.5)], False),  # inside, in front of it
        (70, 50, 0.9, [Box(40, 40, 60, 60, 0.5)], False),  # outside the box
        (50, 50, math.inf, [Box(40, 40, 60, 60, 0.5)], True),  # infinite depth inside: occluded
        (50, 50, None, [Box(40, 40, 60, 60, 0.5)], True),  # missing depth inside: occluded
        (70, 50, math.inf, [Box(40, 40, 60, 60, 0.5)], False),  # infinite depth outside: not
        (50, 50, 0.9, [Box(40, 40, 60, 60, None)], False),  # box without a depth cannot prove it
        (50, 50, 0.9, [Box(0, 0, 10, 10, 0.1), Box(45, 45, 55, 55, 0.6)], True),  # any box
        (60, 60, 0.9, [Box(40, 40, 60, 60, 0.5)], True),  # the edge counts as inside
        (50, 50, 0.9, [], False),
    ],
)
def test_occlusion_rule(u: float, v: float, depth: float | None, boxes: list[Box], expected: bool) -> None:
    assert is_occluded(u, v, depth, boxes) is expected


class FakeHands:
    """Stands in for MediaPipe: one hand at a fixed raw pixel."""

    def __init__(self, pixel: tuple[float, float] | None) -> None:
        self.pixel = pixel

    def detect(self, bgr: np.ndarray, stamp_ns: int) -> list[HandCandidate]:
        if self.pixel is None:
            return []
        h, w = bgr.shape[:2]
        return [HandCandidate(self.pixel, (self.pixel[0] / w, self.pixel[1] / h), "right", 0.9, np.zeros((21, 2)))]

    def close(self) -> None:
        pass


class FakeDetector:
    """Stands in for YOLO: fixed boxes, their depths read from the frame like the real detector does."""

    def __init__(self, found: list[tuple[tuple[float, float, float, float], str, float]]) -> None:
        self.found = found

    def detect(
        self, bgr: np.ndarray, depth_m: np.ndarray | None, stamp_ns: int, region: Region | None = None
    ) -> DetectionSet:
        return DetectionSet(stamp_ns, with_depths(self.found, depth_m, DEPTH))


def pipeline_with(
    pixel: tuple[float, float] | None, found: list[tuple[tuple[float, float, float, float], str, float]]
) -> FramePipeline:
    return FramePipeline(
        "cam0",
        "cam0_optical",
        HandSettings(),
        DEPTH,
        1.0,
        FakeHands(pixel),  # type: ignore[arg-type]
        InlineOccluders(FakeDetector(found)),
    )  # type: ignore[arg-type]


def image_frame(depth: np.ndarray | None, stamp_ns: int = 1_000_000_000, intrinsics=ZED2) -> Frame:
    return Frame(stamp_ns, np.zeros((720, 1280, 3), np.uint8), depth, intrinsics)


@pytest.mark.parametrize(
    ("fingertip_depth", "object_depth", "inside", "expected"),
    [
        (0.9, 0.5, True, True),
        (0.4, 0.5, True, False),
        (0.9, 0.5, False, False),
        (np.inf, 0.5, True, True),
        (np.nan, 0.5, True, True),
        (np.inf, 0.5, False, False),
    ],
)
def test_pipeline_applies_the_rule_with_depths_read_from_the_image(
    fingertip_depth: float, object_depth: float, inside: bool, expected: bool
) -> None:
    depth = np.full((720, 1280), 1.2, dtype=np.float32)
    depth[300:420, 500:620] = object_depth  # the object, centre (560, 360)
    fingertip = (530.0, 340.0) if inside else (800.0, 340.0)
    depth[335:346, int(fingertip[0]) - 5 : int(fingertip[0]) + 6] = fingertip_depth
    result = pipeline_with(fingertip, [((500.0, 300.0, 620.0, 420.0), "apple", 0.8)]).process(image_frame(depth))
    obs = result.observation
    assert obs.hand_detected and obs.occluded is expected
    [box] = obs.occluder_boxes
    assert box.depth_m == pytest.approx(object_depth) and box.class_name == "apple"
    assert obs.occluder_age_s == 0.0
    if math.isfinite(fingertip_depth):
        assert obs.depth_m == pytest.approx(fingertip_depth)
        assert obs.point_camera_m is not None and obs.point_camera_m[2] == pytest.approx(fingertip_depth)
    else:  # missing: no made-up depth, no point, the ray only
        assert obs.depth_m is None and obs.point_camera_m is None
        assert obs.ray_camera is not None and np.linalg.norm(obs.ray_camera) == pytest.approx(1.0)


def test_pipeline_back_projects_the_undistorted_pixel() -> None:
    pytest.importorskip("cv2")  # undistortion
    depth = np.full((720, 1280), 0.75, dtype=np.float32)
    raw = (1100.0, 150.0)
    obs = pipeline_with(raw, []).process(image_frame(depth, intrinsics=ZED2_HD720)).observation
    ((u, v),) = undistort_pixels([raw], ZED2_HD720)
    assert obs.pixel_uv_px == pytest.approx((u, v))
    assert np.hypot(u - raw[0], v - raw[1]) > 1.0  # the ZED 2 distortion moves a corner pixel
    x, y, z = obs.point_camera_m
    assert z == pytest.approx(0.75)
    assert x == pytest.approx((u - ZED2_HD720.cx_px) / ZED2_HD720.fx_px * 0.75)
    assert y == pytest.approx((v - ZED2_HD720.cy_px) / ZED2_HD720.fy_px * 0.75)
    point = np.asarray(obs.point_camera_m)
    assert np.asarray(obs.ray_camera) == pytest.approx(point / np.linalg.norm(point))
    assert obs.intrinsics == ZED2_HD720
    assert FingertipObservation.decode(obs.encode()) == obs


def test_no_hand_and_no_depth_image() -> None:
    pipeline = pipeline_with(None, [((0.0, 0.0, 10.0, 10.0), "cup", 0.5)])
    obs = pipeline.process(image_frame(None)).observation
    assert not obs.hand_detected and obs.pixel_uv_px is None and obs.point_camera_m is None and not obs.occluded
    assert obs.occluder_boxes[0].depth_m is None
    obs = pipeline_with((640.0, 360.0), []).process(image_frame(None, stamp_ns=2)).observation
    assert obs.hand_detected and obs.depth_m is None and obs.point_camera_m is None and obs.ray_camera is not None


def test_stale_boxes_are_not_used() -> None:
    class OldBoxes(InlineOccluders):
        def submit(self, frame: Frame, fingertip_px: tuple[float, float] | None = None) -> None:
            self._latest = DetectionSet(
                frame.stamp_ns - 3_000_000_000, (with_depths([((0.0, 0.0, 1280.0, 720.0), "cup", 0.9)], None, DEPTH))
            )

    pipeline = FramePipeline(
        "cam0", "f", HandSettings(), DEPTH, 1.0, FakeHands((640.0, 360.0)), OldBoxes(FakeDetector([]))
    )  # type: ignore[arg-type]
    obs = pipeline.process(image_frame(None, stamp_ns=5_000_000_000)).observation
    assert obs.occluder_boxes == [] and obs.occluder_age_s is None and not obs.occluded
    assert pipeline.stale_boxes == 1


def test_simulated_frames_skip_the_models_and_share_the_rest() -> None:
    pipeline = FramePipeline.create(
        "cam0", "cam0_optical", HandSettings(model_path=None), OccluderSettings(model_path=None), DEPTH, simulated=True
    )
    assert pipeline.hands is None and pipeline.occluders is None  # no model needed at all
    box = Box(600, 300, 700, 400, 0.5)
    hidden = Frame(1, None, None, ZED2, simulated=SimulatedDetection((650.0, 350.0), 0.52, (box,), True))
    obs = pipeline.process(hidden).observation
    assert obs.occluded and obs.depth_m == pytest.approx(0.52) and obs.occluder_boxes[0].class_name == "sphere"
    hole = Frame(2, None, None, ZED2, simulated=SimulatedDetection((650.0, 350.0), float("nan"), (box,)))
    obs = pipeline.process(hole).observation
    assert obs.occluded and obs.depth_m is None and obs.point_camera_m is None
    away = Frame(3, None, None, ZED2, simulated=SimulatedDetection((100.0, 350.0), 0.8, (box,)))
    assert not pipeline.process(away).observation.occluded
    unseen = Frame(4, None, None, ZED2, simulated=SimulatedDetection(None, float("nan")))
    assert not pipeline.process(unseen).observation.hand_detected
    assert [pipeline.seq] == [4]


# --- occluder passes: full frame, crops around the fingertip --------------------------------------------


def test_full_frame_passes_scale_the_longer_side_and_pad_to_the_stride() -> None:
    assert full_frame((720, 1280), 640) == Region(0, 0, 1280, 720, (384, 640), True)  # not 640x640
    assert full_frame((640, 427), 640).input_hw == (640, 448)  # the portrait photo
    assert full_frame((576, 768), 640).input_hw == (480, 640)
    assert full_frame((360, 640), 640).input_hw == (384, 640)


def test_crops_keep_the_full_frame_scale_and_stay_inside_the_frame() -> None:
    # 320 model pixels at 1280x720 (scale 0.5) are 640 frame pixels, centred on the fingertip.
    assert crop_around((720, 1280), (640.0, 360.0), 640, 320) == Region(320, 40, 960, 680, (320, 320), False)
    corner = crop_around((720, 1280), (5.0, 710.0), 640, 320)
    assert (corner.x0, corner.y0, corner.x1, corner.y1) == (0, 80, 640, 720)
    # At scale 1 a 640x360 frame is shorter than the crop: the crop spans its height.
    small = crop_around((360, 640), (600.0, 10.0), 640, 320)
    assert (small.x0, small.y0, small.x1, small.y1, small.input_hw) == (320, 0, 640, 320, (320, 320))
    assert crop_around((360, 640), (320.0, 180.0), 640, 512).input_hw == (384, 512)
    # A small photo is scaled up: 320 model pixels are 150 of its pixels.
    assert crop_around((200, 300), (150.0, 100.0), 640, 320) == Region(75, 25, 225, 175, (320, 320), False)


def detection(box: tuple[float, float, float, float], name: str = "cup") -> Detection:
    return Detection(box, name, 0.8, None)


def test_a_crop_keeps_what_it_saw_and_the_full_pass_boxes_reaching_out_of_it() -> None:
    crop = Region(320, 40, 960, 680, (320, 320), False)
    hw = (720, 1280)
    old_cup = detection((500.0, 300.0, 560.0, 380.0))  # inside the crop
    far_bottle = detection((1000.0, 100.0, 1100.0, 300.0), "bottle")  # outside it
    table = detection((100.0, 500.0, 1200.0, 720.0), "dining table")  # reaching out of it
    full = [old_cup, far_bottle, table]
    cup_now = detection((510.0, 305.0, 570.0, 385.0))
    table_part = detection((320.0, 500.0, 960.0, 680.0), "dining table")  # cut by the crop's edges
    new_apple = detection((700.0, 200.0, 760.0, 260.0), "apple")
    joined = join_crop(crop, [cup_now, table_part, new_apple], full, hw, 0.5)
    assert set(joined) == {cup_now, new_apple, far_bottle, table}
    # The crop no longer sees the cup: it moved or went, and its old box goes too.
    assert set(join_crop(crop, [], full, hw, 0.5)) == {far_bottle, table}
    # A box reaching out of the crop that the crop now sees whole (the object moved in) is replaced.
    moving = detection((300.0, 100.0, 400.0, 200.0))
    moved = detection((325.0, 100.0, 425.0, 200.0))
    assert join_crop(crop, [moved], [moving], hw, 0.5) == (moved,)
    # A cut fresh box with no full-pass box of its class is a new object: kept as seen.
    entering = detection((320.0, 600.0, 400.0, 680.0), "banana")
    assert join_crop(crop, [entering], full, hw, 0.5) == (entering, far_bottle, table)
    # The frame's own borders cut nothing.
    at_border = Region(0, 80, 640, 720, (320, 320), False)
    assert not at_border.cuts((0.0, 600.0, 100.0, 720.0), hw) and at_border.cuts((500.0, 600.0, 640.0, 700.0), hw)


def test_the_crop_schedule_runs_a_full_pass_first_then_crops_until_it_is_due() -> None:
    schedule = CropSchedule(OccluderSettings(model_path=None, full_frame_period_s=0.5))
    hw, tip = (720, 1280), (640.0, 360.0)
    ms = 1_000_000
    assert schedule.region(hw, tip, 0).full  # nothing to carry over yet
    schedule.join(schedule.region(hw, tip, 0), DetectionSet(0, (detection((0.0, 0.0, 50.0, 50.0)),)), hw)
    crop = schedule.region(hw, tip, 100 * ms)
    assert not crop.full and (crop.x0, crop.y0) == (320, 40)
    joined = schedule.join(crop, DetectionSet(100 * ms, ()), hw)
    assert joined.stamp_ns == 0 and len(joined.detections) == 1  # carried: as old as the full pass
    assert schedule.region(hw, None, 200 * ms).full  # no fingertip: nothing to crop around
    assert schedule.region(hw, tip, 500 * ms).full  # due
    assert schedule.region((360, 640), tip, 200 * ms).full  # another frame size
    never = CropSchedule(OccluderSettings(model_path=None, crop_size_px=0))
    never.join(never.region(hw, tip, 0), DetectionSet(0, ()), hw)
    assert never.region(hw, tip, 1).full


def test_the_stage_crops_around_the_submitted_fingertip() -> None:
    class Recording(FakeDetector):
        def __init__(self, found: list[tuple[tuple[float, float, float, float], str, float]]) -> None:
            super().__init__(found)
            self.regions: list[Region | None] = []

        def detect(
            self, bgr: np.ndarray, depth_m: np.ndarray | None, stamp_ns: int, region: Region | None = None
        ) -> DetectionSet:
            self.regions.append(region)
            return super().detect(bgr, depth_m, stamp_ns, region)

    detector = Recording([((500.0, 300.0, 620.0, 420.0), "apple", 0.8)])
    stage = InlineOccluders(detector, CropSchedule(OccluderSettings(model_path=None)))  # type: ignore[arg-type]
    pipeline = FramePipeline("cam0", "f", HandSettings(), DEPTH, 1.0, FakeHands((530.0, 340.0)), stage)  # type: ignore[arg-type]
    depth = np.full((720, 1280), 1.2, dtype=np.float32)
    depth[300:420, 500:620] = 0.5  # the object, in front of the fingertip
    depth[335:346, 525:536] = 0.9
    for k in range(3):
        obs = pipeline.process(image_frame(depth, stamp_ns=(k + 1) * 50_000_000)).observation
        assert obs.occluded and obs.occluder_boxes[0].depth_m == pytest.approx(0.5)
    assert [r is not None and r.full for r in detector.regions] == [True, False, False]
    assert (detector.regions[1].x0, detector.regions[1].y0) == (210, 20)  # 640x640 around (530, 340)
    assert stage.runs == 3 and stage.full_runs == 1 and [full for full, _ in stage.durations_s] == [True, False, False]


@pytest.mark.parametrize(
    ("occluders", "message"),
    [
        ({"crop_size_px": 300}, r"perception\.occluders\.crop_size_px = 300 .*multiple of 32"),
        ({"crop_size_px": 640}, r"perception\.occluders\.crop_size_px = 640 .*smaller than image_size \(640\)"),
        ({"image_size": 320, "crop_size_px": 320}, r"perception\.occluders\.crop_size_px = 320 .*image_size \(320\)"),
        ({"full_frame_period_s": 1.0}, r"perception\.occluders\.full_frame_period_s = 1\.0 .*max_age_s \(1\.0\)"),
        ({"full_frame_period_s": 0}, r"perception\.occluders\.full_frame_period_s = 0 .*greater than 0"),
    ],
)
def test_bad_crop_settings_name_the_setting(tmp_path: Path, occluders: dict[str, float], message: str) -> None:
    path = tmp_path / "perception.toml"
    path.write_text(tomli_w.dumps({"occluders": occluders}))
    with pytest.raises(SettingsError, match=message):
        load_settings(PerceptionSettings, "perception", path)


# --- hand choice, intrinsics -----------------------------------------------------------------------------


def candidate(u: float, score: float, handedness: str) -> HandCandidate:
    return HandCandidate((u, 100.0), (u / 640, 0.2), handedness, score, np.zeros((21, 2)))  # type: ignore[arg-type]


def test_hand_selection_modes() -> None:
    left, right = candidate(100, 0.6, "left"), candidate(500, 0.9, "right")
    assert HandSelector(HandSettings(select="score")).choose([left, right], 0) is right
    by_label = HandSelector(HandSettings(select="handedness", handedness="left"))
    assert by_label.choose([left, right], 0) is left
    assert by_label.choose([right], 1) is None  # the wanted hand is not seen: no hand
    closest = HandSelector(HandSettings(select="closest", closest_memory_s=0.5))
    assert closest.choose([left, right], 0) is right  # nothing to be close to yet: the best score
    assert closest.choose([candidate(480, 0.3, "left"), candidate(120, 0.95, "right")], 100_000_000).pixel_px[0] == 480
    # After the memory has expired the best score wins again.
    assert closest.choose([candidate(470, 0.3, "left"), candidate(120, 0.95, "right")], 2_000_000_000).score == 0.95


def test_intrinsics_are_scaled_to_the_image() -> None:
    half = fit_intrinsics(ZED2_HD720, 640, 360)
    assert half.fx_px == pytest.approx(ZED2_HD720.fx_px / 2) and half.fy_px == pytest.approx(ZED2_HD720.fy_px / 2)
    assert half.cx_px == pytest.approx((ZED2_HD720.cx_px + 0.5) / 2 - 0.5)
    assert half.distortion_k1_k2_p1_p2_k3 == ZED2_HD720.distortion_k1_k2_p1_p2_k3
    assert fit_intrinsics(ZED2_HD720, 1280, 720) is ZED2_HD720
    with pytest.raises(ValueError, match="1280x720"):
        fit_intrinsics(ZED2_HD720, 640, 360, scale=False)


# --- settings and errors ---------------------------------------------------------------------------------


def test_settings_from_toml_select_the_source_backend(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "perception.toml"
    path.write_text(
        'camera = "cam1"\n[source]\ntype = "video"\npath = "/data/clip.mp4"\ndepth = 0.6\n'
        '[occluders]\nrate_hz = 5\nclasses = ["apple", "orange"]\n[hand]\nselect = "closest"\n'
    )
    monkeypatch.setenv("LAIF_PERCEPTION__DEPTH__WINDOW_PX", "7")
    settings = load_settings(PerceptionSettings, "perception", path)
    assert settings.source.type == "video" and settings.source.depth == 0.6
    assert settings.occluders.rate_hz == 5 and settings.occluders.classes == ["apple", "orange"]
    assert settings.hand.select == "closest" and settings.depth.window_px == 7
    assert settings.optical_frame == "cam1_optical"
    path.write_text('[source]\ntype = "kinect"\n')
    with pytest.raises(SettingsError, match="perception.source"):
        load_settings(PerceptionSettings, "perception", path)
    assert PerceptionSettings().source.type == "sim"


def test_the_example_settings_load() -> None:
    settings = load_settings(PerceptionSettings, "perception", Path(__file__).parents[4] / "deploy" / "perception.toml")
    assert settings.source.type == "zed" and settings.occluders.exclude_classes == ["person"]
    assert not settings.preview.enabled


def test_model_paths_default_to_laif_models(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_MODELS", "/models/here")
    assert HandSettings().model_path == Path("/models/here/hand_landmarker.task")
    assert OccluderSettings().model_path == Path("/models/here/yolov8n_int8.tflite")
    monkeypatch.delenv("LAIF_MODELS")
    assert HandSettings().model_path is None


def test_missing_model_files_fail_naming_the_setting_and_path(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere" / "hand_landmarker.task"
    with pytest.raises(ModelFileError) as info:
        HandDetector(HandSettings(model_path=missing))
    assert "perception.hand.model_path" in str(info.value) and str(missing) in str(info.value)
    with pytest.raises(ModelFileError, match="perception.hand.model_path is not set"):
        HandDetector(HandSettings(model_path=None))
    empty = tmp_path / "empty.tflite"
    empty.write_bytes(b"")
    with pytest.raises(ModelFileError, match=r"perception\.occluders\.model_path = '.*empty\.tflite'.*empty"):
        OccluderDetector(OccluderSettings(model_path=empty), DEPTH)
    with pytest.raises(ModelFileError, match=r"perception\.occluders\.model_path = '.*': cannot read"):
        OccluderDetector(OccluderSettings(model_path=tmp_path), DEPTH)  # a folder


def test_unavailable_backends_give_clear_errors() -> None:
    mcap = PerceptionSettings(source={"type": "mcap", "path": "/tmp/no-such-run.mcap"}).source.create()
    with pytest.raises(SettingsError, match="perception.source.path"):
        mcap.connect(SourceContext())
    zed = PerceptionSettings(source={"type": "zed"}).source.create()
    with pytest.raises(SettingsError, match="pyzed.*ZED SDK"):
        zed.connect(SourceContext())
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        realsense = PerceptionSettings(source={"type": "realsense"}).source.create()
        with pytest.raises(SettingsError, match="needs the pyrealsense2 package"):
            realsense.connect(SourceContext())


def test_live_grabber_keeps_only_the_newest_frame_and_reports_the_end() -> None:
    from laif.services.perception.sources.base import LatestFrameGrabber, SourceEnded

    produced = iter(range(200))

    def grab() -> Frame:
        index = next(produced, None)
        if index is None:
            raise SourceEnded
        time.sleep(0.001)  # a camera's frame time
        return Frame(index + 1, None, None, ZED2, index)

    grabber = LatestFrameGrabber(grab, "test-grabber")
    seen = []
    for frame in grabber.frames(threading.Event()):
        seen.append(frame.index)
        time.sleep(0.02)  # a slow consumer
    grabber.close()
    assert seen == sorted(seen) and len(set(seen)) == len(seen)
    assert seen[-1] == 199 and len(seen) < 100 and grabber.dropped > 100

    def broken() -> Frame:
        raise OSError("camera unplugged")

    grabber = LatestFrameGrabber(broken, "test-grabber")
    with pytest.raises(OSError, match="unplugged"):
        list(grabber.frames(threading.Event()))
    grabber.close()


def test_preview_message_is_foxglove_shaped() -> None:
    message = CompressedImage.from_bytes(1_700_000_000_123_456_789, b"\xff\xd8jpeg\xff\xd9", frame_id="cam0_optical")
    assert message.timestamp.sec == 1_700_000_000 and message.timestamp.nsec == 123_456_789
    assert message.format == "jpeg" and CompressedImage.decode(message.encode()) == message
    bad = message.model_dump(mode="json") | {"stamp_ns": 5}
    with pytest.raises(Exception, match="differs from stamp_ns"):
        CompressedImage.model_validate(bad)


def test_tracked_hands_default_follows_the_selection() -> None:
    assert HandSettings().tracked_hands == 1
    assert HandSettings(select="closest").tracked_hands == 2
    assert HandSettings(select="handedness", num_hands=3).tracked_hands == 3


def test_image_folder_with_aligned_millimetre_depth(tmp_path: Path) -> None:
    cv2 = pytest.importorskip("cv2")
    from laif.services.perception.sources import VideoSourceConfig

    colour, depth = tmp_path / "colour", tmp_path / "depth"
    colour.mkdir()
    depth.mkdir()
    for i in range(3):
        cv2.imwrite(str(colour / f"{i:03d}.png"), np.full((36, 64, 3), 40 * i, np.uint8))
        mm = np.full((36, 64), 500 + 100 * i, np.uint16)
        mm[0, 0] = 0  # a hole
        cv2.imwrite(str(depth / f"{i:03d}.png"), mm)
    source = VideoSourceConfig(path=colour, depth=depth).create()
    source.connect(SourceContext())
    frames = list(source.frames(threading.Event()))
    source.disconnect()
    assert [f.index for f in frames] == [0, 1, 2]
    assert [Path(f.source_name).name for f in frames] == ["000.png", "001.png", "002.png"]
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(frames, frames[1:], strict=False))
    assert frames[2].depth_m[5, 5] == pytest.approx(0.7) and math.isnan(frames[2].depth_m[0, 0])
    assert frames[0].intrinsics == fit_intrinsics(ZED2_HD720, 64, 36)
    (depth / "002.png").unlink()
    with pytest.raises(SettingsError, match="2 depth images for 3 colour images"):
        VideoSourceConfig(path=colour, depth=depth).create().connect(SourceContext())
    with pytest.raises(SettingsError, match="no such file"):
        VideoSourceConfig(path=tmp_path / "missing.mp4").create().connect(SourceContext())


@pytest.mark.parametrize(
    ("missing", "build", "what"),
    [
        ("mediapipe", lambda: HandDetector(HandSettings()), "the hand detector (MediaPipe) needs mediapipe"),
        (
            "torch",
            lambda: OccluderDetector(OccluderSettings(), DepthSettings()),
            "the occluder detector (YOLO) needs torch",
        ),
    ],
)
def test_a_detector_without_the_perception_extra_says_in_one_line_which_extra_to_install(
    missing: str, build: Callable[[], object], what: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, missing, None)  # as on a core install: importing it fails
    with pytest.raises(SettingsError) as raised:
        build()  # before the model file is looked for: the extra is the first thing missing
    message = str(raised.value)
    assert (
        message.startswith(what)
        and message.endswith("install the perception extra, pip install 'laif[perception]'")
        and "\n" not in message
    )
