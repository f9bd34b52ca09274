"""Perception with the real models on the real media: MediaPipe fingertips, YOLO occluders, the service on a video.

Needs the ``perception`` extra (mediapipe, ultralytics, ai-edge-litert,
OpenCV) and the shared model and media folders (``$LAIF_MODELS``,
``$LAIF_MEDIA``); skipped without them.
"""

from __future__ import annotations

import base64
import copy
import json
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, QueryFailed, ZenohSettings
from laif.common.errors import ModelFileError, SettingsError
from laif.common.messages import CompressedImage, FingertipObservation, ServiceStatus
from support.services import ServiceThread
from support.shared import shared_path
from support.waiting import wait_for

cv2 = pytest.importorskip("cv2")
mp = pytest.importorskip("mediapipe")
pytest.importorskip("ultralytics")
pytest.importorskip("ai_edge_litert")

MODELS = shared_path("LAIF_MODELS", "models")
MEDIA = shared_path("LAIF_MEDIA", "media")
HAND_MODEL = MODELS / "hand_landmarker.task"
YOLO_MODEL = MODELS / "yolov8n_int8.tflite"
if not (HAND_MODEL.is_file() and YOLO_MODEL.is_file() and MEDIA.is_dir()):
    pytest.skip(f"models or media missing under {MODELS} / {MEDIA}", allow_module_level=True)

from laif.bench import occluder_quality  # noqa: E402
from laif.common.reference import ZED2_HD720  # noqa: E402
from laif.services.perception.camera import fit_intrinsics, undistort_pixels  # noqa: E402
from laif.services.perception.depth import DepthSettings  # noqa: E402
from laif.services.perception.detections import box_iou, crop_around  # noqa: E402
from laif.services.perception.hands import HandCandidate, HandSettings  # noqa: E402
from laif.services.perception.occluders import (  # noqa: E402
    CropSchedule,
    InlineOccluders,
    OccluderDetector,
    OccluderSettings,
    UltralyticsYolo,
)
from laif.services.perception.pipeline import FramePipeline  # noqa: E402
from laif.services.perception.service import PerceptionService  # noqa: E402
from laif.services.perception.settings import PerceptionSettings  # noqa: E402
from laif.services.perception.sources import Frame  # noqa: E402
from laif.services.perception.yolo_litert import GraphNotResizable, LiteRTYolo, decode_head, sized_graph  # noqa: E402

HAND_IMAGES = ("hand_landmarker_test_image.jpg", "hand_thumb_up.jpg")
VIDEO = MEDIA / "hand_landmarker_test_video.mp4"


@pytest.fixture(autouse=True)
def models_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_MODELS", str(MODELS))


def mediapipe_image_mode_fingertip(path: Path) -> tuple[float, float]:
    """Landmark 8 of the most confident hand from MediaPipe's own IMAGE-mode call, in pixels."""
    from mediapipe.tasks.python import BaseOptions, vision

    options = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(HAND_MODEL)), running_mode=vision.RunningMode.IMAGE, num_hands=2
    )
    with vision.HandLandmarker.create_from_options(options) as landmarker:
        image = mp.Image.create_from_file(str(path))
        result = landmarker.detect(image)
    assert result.hand_landmarks, f"MediaPipe finds no hand in {path.name}"
    best = max(range(len(result.hand_landmarks)), key=lambda i: result.handedness[i][0].score)
    tip = result.hand_landmarks[best][8]
    return tip.x * image.width, tip.y * image.height


def test_detect_command_finds_fingertips_and_occluders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from laif.cli import main as laif_main

    folder = tmp_path / "images"
    folder.mkdir()
    for name in (*HAND_IMAGES, "dog.jpg"):
        shutil.copy(MEDIA / name, folder / name)
    annotated = tmp_path / "annotated"
    assert (
        laif_main(["perception", "detect", str(folder), "--json", "--depth", "0.6", "--annotate", str(annotated)]) == 0
    )
    records = {Path(r["source"]).name: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert set(records) == {*HAND_IMAGES, "dog.jpg"}
    for name in HAND_IMAGES:
        record = records[name]
        expected = mediapipe_image_mode_fingertip(MEDIA / name)
        assert record["hand_detected"] and record["hands_seen"] >= 1
        assert np.hypot(*np.subtract(record["pixel_raw_px"], expected)) < 2.0, (name, record["pixel_raw_px"], expected)
        height, width = cv2.imread(str(MEDIA / name)).shape[:2]
        assert record["normalised_xy"] == pytest.approx([expected[0] / width, expected[1] / height], abs=4e-3)
        assert record["handedness"] in ("left", "right") and 0.5 < record["score"] <= 1.0
        # The ZED 2 defaults scaled to the photo; the constant depth back-projects through the undistorted pixel.
        intrinsics = fit_intrinsics(ZED2_HD720, width, height)
        ((u, v),) = undistort_pixels([record["pixel_raw_px"]], intrinsics)
        assert record["pixel_uv_px"] == pytest.approx([u, v])
        assert record["depth_m"] == pytest.approx(0.6)
        assert record["point_camera_m"] == pytest.approx(
            [(u - intrinsics.cx_px) / intrinsics.fx_px * 0.6, (v - intrinsics.cy_px) / intrinsics.fy_px * 0.6, 0.6]
        )
        assert (annotated / f"{Path(name).stem}.jpg").is_file()
    dog = records["dog.jpg"]
    classes = {box["class"] for box in dog["boxes"]}
    assert {"dog", "bicycle"} <= classes and classes & {"car", "truck"}, classes
    assert "person" not in classes
    assert all(box["depth_m"] == pytest.approx(0.6) for box in dog["boxes"])
    assert cv2.imread(str(annotated / "dog.jpg")).shape == cv2.imread(str(MEDIA / "dog.jpg")).shape


@pytest.mark.parametrize("name", HAND_IMAGES)
def test_service_mode_fingertip_matches_mediapipe_image_mode(name: str) -> None:
    """The service's VIDEO-mode landmarker on a single frame gives MediaPipe's IMAGE-mode pixel within 2 px."""
    pipeline = FramePipeline.create(
        "cam0", "cam0_optical", HandSettings(model_path=HAND_MODEL), OccluderSettings(enabled=False), DepthSettings()
    )
    try:
        bgr = cv2.imread(str(MEDIA / name))
        intrinsics = fit_intrinsics(ZED2_HD720, bgr.shape[1], bgr.shape[0])
        result = pipeline.process(Frame(time.time_ns(), bgr, None, intrinsics))
    finally:
        pipeline.close()
    expected = mediapipe_image_mode_fingertip(MEDIA / name)
    assert result.observation.hand_detected and result.raw_pixel_px is not None
    assert np.hypot(*np.subtract(result.raw_pixel_px, expected)) < 2.0
    # No depth image: the depth is missing, never made up; the ray is still given.
    assert result.observation.depth_m is None and result.observation.point_camera_m is None
    assert result.observation.ray_camera is not None


@pytest.fixture(scope="module")
def detector() -> OccluderDetector:
    return OccluderDetector(OccluderSettings(model_path=YOLO_MODEL), DepthSettings())


@pytest.fixture(scope="module")
def before(detector: OccluderDetector) -> occluder_quality.Before:
    """The detection before the resized passes: ultralytics' own predict at 640x640."""
    return occluder_quality.Before(detector)


def test_the_shipped_tflite_runs_at_other_sizes_with_its_own_arithmetic(detector: OccluderDetector) -> None:
    from ai_edge_litert.interpreter import Interpreter

    assert isinstance(detector.backend, LiteRTYolo)  # the rewrite passed its check against the original at load
    model = YOLO_MODEL.read_bytes()
    original = Interpreter(model_content=model, num_threads=1)
    original.allocate_tensors()
    image = cv2.resize(cv2.imread(str(MEDIA / "dog.jpg")), (640, 640))[None, :, :, ::-1].astype(np.float32) / 255
    original.set_tensor(original.get_input_details()[0]["index"], image)
    original.invoke()
    expected = original.get_tensor(original.get_output_details()[0]["index"])[0]
    expected[:4] *= 640  # the export's boxes are normalised
    for input_hw, cells in (((640, 640), [(80, 80), (40, 40), (20, 20)]), ((384, 640), [(48, 80), (24, 40), (12, 20)])):
        sized = Interpreter(model_content=sized_graph(model, input_hw, 80), num_threads=1)
        sized.allocate_tensors()
        assert [tuple(d["shape"][1:3]) for d in sized.get_output_details()] == cells
        if input_hw == (640, 640):
            sized.set_tensor(sized.get_input_details()[0]["index"], image)
            sized.invoke()
            got = decode_head([sized.get_tensor(d["index"]) for d in sized.get_output_details()], input_hw)
            assert got.shape == (84, 8400)
            assert np.abs(got[:4] - expected[:4]).max() < 0.01 and np.abs(got[4:] - expected[4:]).max() < 1e-5
            # Leaving out the cells that NMS drops first (best score <= the threshold) changes nothing else.
            kept = decode_head([sized.get_tensor(d["index"]) for d in sized.get_output_details()], input_hw, 0.3)
            assert 0 < kept.shape[1] < 100 and np.array_equal(kept, got[:, got[4:].max(axis=0) > 0.3])
    with pytest.raises(ValueError, match="multiple of 32"):
        sized_graph(model, (360, 640), 80)
    with pytest.raises(GraphNotResizable, match="0 head maps of 143 channels"):
        sized_graph(model, (384, 640), 79)


@pytest.mark.parametrize("photo", occluder_quality.PHOTOS)
def test_the_resized_and_cropped_passes_find_the_boxes_found_before(
    detector: OccluderDetector, before: occluder_quality.Before, photo: str
) -> None:
    """The full-frame pass and crops around every box against ultralytics' own predict at 640x640 (the figures of
    ``laif bench perception``): every box matched by class, none found on one side only unless its score is
    within 0.05 of the threshold, and the IoU of each pair printed."""
    quality = occluder_quality.photo_quality(detector, before, cv2.imread(str(MEDIA / photo)))
    print(photo, json.dumps(quality))
    assert quality["unmatched_not_marginal"] == 0, quality
    if quality["boxes_before"]:
        # The large, ill-bounded dining table of the tabletop photo moves most (0.68): the square input pads its edge.
        assert quality["iou_full_min"] >= 0.6 and quality["iou_crop_min"] >= 0.6
        assert quality["iou_full_mean"] >= 0.9
    expected = {"object_detection_test_image.jpg": 6, "dog.jpg": 4}.get(photo, 0)
    assert quality["boxes_before"] == expected == quality["boxes_full"]


def test_weights_it_cannot_resize_go_through_ultralytics_on_the_same_regions(detector: OccluderDetector) -> None:
    """The fallback backend (ultralytics' predict, here the fixed-size .tflite at its own 640x640): on the full
    frame the boxes of the resized pass; on a crop ultralytics' boxes of the crop image, in frame pixels."""
    from ultralytics import YOLO

    model = YOLO(str(YOLO_MODEL), task="detect")
    fallback = copy.copy(detector)
    fallback.backend = UltralyticsYolo(model, detector.settings, detector.class_ids)
    bgr = cv2.resize(cv2.imread(str(MEDIA / "dog.jpg")), (1280, 720))
    resized = {d.class_name: d.box_px for d in detector.detect(bgr, None, 0).detections}
    fixed = {d.class_name: d.box_px for d in fallback.detect(bgr, None, 0).detections}
    assert set(fixed) == set(resized) and "dog" in fixed, (fixed, resized)
    assert all(box_iou(fixed[name], resized[name]) > 0.9 for name in fixed)
    crop = crop_around((720, 1280), (450.0, 360.0), 640, 320)
    window = np.ascontiguousarray(bgr[crop.y0 : crop.y1, crop.x0 : crop.x1])
    own = model.predict(window, conf=0.3, iou=0.5, classes=detector.class_ids, verbose=False)[0].boxes.xyxy.numpy()
    found = np.array([d.box_px for d in fallback.detect(bgr, None, 0, crop).detections])
    assert len(found) == len(own) > 0
    assert np.abs(found - (own + [crop.x0, crop.y0, crop.x0, crop.y0])).max() < 1e-3


class FixedFingertip:
    """The hand stage with the fingertip where the test puts it: the photo has no hand, the occluders are real."""

    def __init__(self, pixel: tuple[float, float]) -> None:
        self.pixel = pixel

    def detect(self, bgr: np.ndarray, stamp_ns: int) -> list[HandCandidate]:
        h, w = bgr.shape[:2]
        return [HandCandidate(self.pixel, (self.pixel[0] / w, self.pixel[1] / h), "right", 0.9, np.zeros((21, 2)))]

    def close(self) -> None:
        pass


@pytest.mark.parametrize(
    ("fingertip_depth_m", "inside", "occluded"),
    [(0.9, True, True), (0.3, True, False), (np.nan, True, True), (0.9, False, False)],
)
def test_the_occlusion_rule_holds_on_crop_passes_of_the_real_detector(
    detector: OccluderDetector, fingertip_depth_m: float, inside: bool, occluded: bool
) -> None:
    """SPEC section 3 on the dog photo at 1280x720: the dog's box (depth 0.5 m at its centre) hides a fingertip
    inside it that is deeper, not one in front of it or outside; after the first pass, the boxes come from crops."""
    bgr = cv2.resize(cv2.imread(str(MEDIA / "dog.jpg")), (1280, 720))
    [dog] = [d for d in detector.detect(bgr, None, 0).detections if d.class_name == "dog"]
    x0, y0, x1, y1 = (int(v) for v in dog.box_px)
    depth = np.full((720, 1280), 3.0, dtype=np.float32)
    depth[y0:y1, x0:x1] = 0.5
    tip = (float(x0 + 15), float(y0 + 15)) if inside else (1250.0, 30.0)
    depth[int(tip[1]) - 5 : int(tip[1]) + 6, int(tip[0]) - 5 : int(tip[0]) + 6] = fingertip_depth_m
    stage = InlineOccluders(detector, CropSchedule(detector.settings))
    pipeline = FramePipeline("cam0", "cam0_optical", HandSettings(), DepthSettings(), 1.0, FixedFingertip(tip), stage)  # type: ignore[arg-type]
    for k in range(3):
        obs = pipeline.process(Frame((k + 1) * 66_000_000, bgr, depth, ZED2_HD720)).observation
        assert obs.occluded is occluded, k
        boxes = {b.class_name: b for b in obs.occluder_boxes}
        assert {"dog", "bicycle"} <= set(boxes) and boxes["dog"].depth_m == pytest.approx(0.5)
    assert stage.runs == 3 and stage.full_runs == 1


def test_yolo_class_list_is_checked_against_the_model() -> None:
    with pytest.raises(SettingsError, match=r"perception\.occluders\.classes.*'unicorn'"):
        OccluderDetector(OccluderSettings(model_path=YOLO_MODEL, classes=["apple", "unicorn"]), DepthSettings())


def test_files_that_are_not_models_fail_naming_the_setting(tmp_path: Path) -> None:
    from laif.services.perception.hands import HandDetector

    fake_task = tmp_path / "hand_landmarker.task"
    fake_task.write_bytes(b"not a model" * 100)
    with pytest.raises(ModelFileError, match=r"perception\.hand\.model_path = '.*hand_landmarker\.task'"):
        HandDetector(HandSettings(model_path=fake_task))
    fake_tflite = tmp_path / "yolo.tflite"
    fake_tflite.write_bytes(b"not a model" * 100)
    with pytest.raises(ModelFileError, match=r"perception\.occluders\.model_path = '.*yolo\.tflite'"):
        OccluderDetector(OccluderSettings(model_path=fake_tflite), DepthSettings())


def test_service_publishes_an_observation_for_the_frames_with_a_hand(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    capture = cv2.VideoCapture(str(VIDEO))
    frame_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    capture.release()
    assert frame_count == 202  # a hand in every frame (shared/README.md)
    settings = PerceptionSettings(
        cell="video",
        zenoh=client_settings,
        camera="cam0",
        source={"type": "video", "path": str(VIDEO), "depth": 0.6},
        occluders={"rate_hz": 10.0},
        preview={"enabled": True, "rate_hz": 5.0},
    )
    bus = open_bus("video")
    observations: list[FingertipObservation] = []
    previews: list[CompressedImage] = []
    bus.subscribe(keys.FINGERTIP.key("video", camera="cam0"), FingertipObservation, observations.append)
    bus.subscribe(keys.PREVIEW.key("video", camera="cam0"), CompressedImage, previews.append)
    service = ServiceThread(PerceptionService, settings)

    def status() -> ServiceStatus:
        return bus.query(keys.STATUS.key("video", service="perception"), ServiceStatus, timeout_s=5.0)[0]

    def source_finished() -> bool:
        assert service.exit_code is None, "the perception service ended"
        try:
            return bool(status().details.get("source_finished"))
        except QueryFailed:  # not up yet
            return False

    try:
        assert wait_for(source_finished, 120.0, poll_s=0.2)
        details = status().details
        assert wait_for(lambda: len(observations) >= details["frames"])  # the last observations in flight
    finally:
        code = service.stop(20.0)
    assert code == 0
    assert details["source_finished"] and details["frames"] == frame_count
    assert len(observations) == frame_count
    detected = [o for o in observations if o.hand_detected]
    assert len(detected) >= 0.95 * frame_count, f"{len(detected)} of {frame_count} frames with a hand"
    stamps = [o.stamp_ns for o in observations]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False)), "capture stamps not increasing"
    assert [o.seq for o in observations] == list(range(frame_count))
    for obs in detected:
        assert obs.depth_m == pytest.approx(0.6) and obs.point_camera_m[2] == pytest.approx(0.6)
        assert obs.intrinsics.width_px == 640 and obs.intrinsics.height_px == 360
        assert 0.0 < obs.hand_score <= 1.0
    # The detector runs on its own schedule: boxes (possibly none) with their age at capture.
    aged = [o.occluder_age_s for o in observations if o.occluder_age_s is not None]
    assert details["occluder_runs"] > 0 and len(aged) > 0.5 * frame_count and min(aged) >= 0.0
    assert details["detection_rate"] >= 0.95
    assert previews, "no preview image"
    image = cv2.imdecode(np.frombuffer(base64.b64decode(previews[0].data), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (360, 640, 3) and previews[0].format == "jpeg"
    assert previews[0].stamp_ns in set(stamps)


def test_opencv_source_reads_a_capture_device_without_depth() -> None:
    """The webcam backend, fed the real video through ``cv2.VideoCapture`` (which takes a file as its device)."""
    from laif.services.perception.sources import OpenCVSourceConfig, SourceContext

    source = OpenCVSourceConfig(device=str(VIDEO)).create()
    source.connect(SourceContext())
    stop = threading.Event()
    frames: list[Frame] = []
    try:
        for frame in source.frames(stop):
            frames.append(frame)
            if len(frames) == 5:
                stop.set()
    finally:
        source.disconnect()
    assert len(frames) == 5 and all(f.depth_m is None and f.bgr.shape == (360, 640, 3) for f in frames)
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(frames, frames[1:], strict=False))
    assert frames[0].intrinsics == fit_intrinsics(ZED2_HD720, 640, 360)
