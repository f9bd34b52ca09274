"""``laif bench perception``: the real perception service on a 1280x720 video, both stages running.

The shared hand video (640x360) is scaled to 1280x720 with OpenCV into a
temporary folder; the service reads it as fast as it processes it (no frame
dropped, looping for the full run), with a constant depth, MediaPipe on every
frame and YOLO on its own thread asked for 20 Hz (the target is 15),
full-frame passes every ``full_frame_period_s`` and crops around the
fingertip between them: the top-level figures. The full run adds ``camera_60fps``, the same video
played at 60 frames a second like a live camera (which leaves the detector
more of the CPU), and ``full_frame_only``, the service without crops. A
subscriber on another Zenoh session (through an in-process router) counts
the observations and measures capture-to-receipt latency; the detector rate
comes from the service's status. First, with nothing else running, the
``detect_ms_*`` and ``detection_*`` figures of :mod:`.occluder_quality`:
the detection before the resized passes (ultralytics' own predict at
640x640) against a full-frame and a crop pass, their times on a 1280x720
frame and the boxes they find on the shared photos. Needs the
``perception`` extra and ``$LAIF_MODELS`` / ``$LAIF_MEDIA`` (default
``../shared/...``).
"""

from __future__ import annotations

import os
import platform
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.errors import SettingsError
from laif.common.messages import FingertipObservation, ServiceStatus
from laif.common.service import run_service

REPO = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT = 1280, 720


def shared_folder(env: str, default: str) -> Path:
    return Path(os.environ.get(env, str(REPO.parent / "shared" / default)))


def scaled_video(source: Path, target: Path, width: int = WIDTH, height: int = HEIGHT) -> tuple[Path, int]:
    """``source`` scaled to ``width`` x ``height`` (mp4v) at ``target``; returns (path, frames)."""
    import cv2

    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise SettingsError(f"cannot open the benchmark video {source}")
    fps = capture.get(cv2.CAP_PROP_FPS) or 30.0
    writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    frames = 0
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        writer.write(cv2.resize(frame, (width, height), interpolation=cv2.INTER_LINEAR))
        frames += 1
    capture.release()
    writer.release()
    return target, frames


def measure(
    video: Path,
    duration_s: float,
    warmup_s: float,
    occluders: dict[str, Any],
    camera_fps: float | None,
    hand: dict[str, Any] | None = None,
    window: Callable[[], None] | None = None,
    on_ready: Callable[[], None] = lambda: None,
) -> dict[str, Any]:
    """The service on ``video`` (looped) for ``warmup_s`` then ``duration_s``.

    ``occluders`` and ``hand`` override occluder and hand settings; ``camera_fps`` plays the video like a
    camera at that rate (None: as fast as it is processed). ``window``, when given, is the measured window
    instead of ``duration_s``: it returns when the window is over; ``on_ready`` is called as it opens.
    """
    paced = {"realtime": True, "fps": camera_fps} if camera_fps is not None else {}
    from laif.services.perception.service import PerceptionService
    from laif.services.perception.settings import PerceptionSettings

    endpoint = free_loopback_endpoint()
    client = ZenohSettings(mode="client", connect=[endpoint])
    settings = PerceptionSettings(
        cell="bench",
        zenoh=client,
        camera="bench",
        log_level="WARNING",
        source={"type": "video", "path": str(video), "depth": 0.6, "loop": True, **paced},
        occluders=occluders,
        hand=hand or {},
    )
    received: list[tuple[int, int, bool]] = []  # (receipt ns, capture ns, hand detected)
    lock = threading.Lock()

    def on_observation(obs: FingertipObservation) -> None:
        now = time.time_ns()
        with lock:
            received.append((now, obs.stamp_ns, obs.hand_detected))

    stop = threading.Event()
    with router([endpoint]), open_session(client) as session, Bus(session, "bench") as bus:
        bus.subscribe(keys.FINGERTIP.key("bench", camera="bench"), FingertipObservation, on_observation)
        runner = threading.Thread(target=run_service, args=(PerceptionService, settings, stop), daemon=True)
        started = time.monotonic()
        runner.start()
        status_key = keys.STATUS.key("bench", service=keys.Service.PERCEPTION)

        def status() -> dict[str, Any]:
            return bus.query(status_key, ServiceStatus, timeout_s=5.0)[0].details

        try:
            deadline = time.monotonic() + 120.0
            while not received and time.monotonic() < deadline:
                if not runner.is_alive():
                    raise RuntimeError("the perception service stopped during start-up (see its log)")
                time.sleep(0.05)
            start_up_s = time.monotonic() - started
            time.sleep(warmup_s)
            first = status()
            window_start = time.time_ns()
            on_ready()
            (window or (lambda: time.sleep(duration_s)))()
            window_end = time.time_ns()
            last = status()
        finally:
            stop.set()
            runner.join(timeout=20.0)
    with lock:
        window = [r for r in received if window_start <= r[0] <= window_end]
    latencies_ms = np.array([(now - stamp) * 1e-6 for now, stamp, _ in window])
    elapsed_s = (window_end - window_start) * 1e-9
    runs = last["occluder_runs"] - first["occluder_runs"]
    full_runs = last["occluder_full_runs"] - first["occluder_full_runs"]
    return {
        "fingertip_hz": len(window) / elapsed_s,
        "occluder_hz": runs / elapsed_s,
        "occluder_full_frame_hz": full_runs / elapsed_s,
        "frame_to_publish_ms_p50": float(np.percentile(latencies_ms, 50)),
        "frame_to_publish_ms_p99": float(np.percentile(latencies_ms, 99)),
        "detection_rate": float(np.mean([d for _, _, d in window])),
        "observations": len(window),
        "window_s": elapsed_s,
        "start_up_s": start_up_s,
        "service_capture_to_put_ms_p50": last["frame_to_publish_ms_p50"],
        "occluder_detect_ms_p50": last["occluder_ms_p50"],
        "occluder_full_frame_ms_p50": last["occluder_full_ms_p50"],
        "occluder_crop_ms_p50": last["occluder_crop_ms_p50"],
    }


def run(quick: bool = False) -> dict[str, Any]:
    import cv2

    from laif.bench import occluder_quality

    media = shared_folder("LAIF_MEDIA", "media")
    models = shared_folder("LAIF_MODELS", "models")
    os.environ.setdefault("LAIF_MODELS", str(models))
    # Asked for a third more than the 15 Hz target: the figure is the rate the detector keeps up, not the cap.
    occluders = {"rate_hz": 20.0, "crop_size_px": 320, "full_frame_period_s": 0.5}
    frame = cv2.resize(cv2.imread(str(media / "dog.jpg")), (WIDTH, HEIGHT))
    quality = occluder_quality.run(media, models / "yolov8n_int8.tflite", frame, repeats=4 if quick else 10)
    with tempfile.TemporaryDirectory(prefix="laif-bench-perception-") as folder:
        video, frames = scaled_video(media / "hand_landmarker_test_video.mp4", Path(folder) / "hands_1280x720.mp4")
        results = measure(
            video,
            duration_s=5.0 if quick else 20.0,
            warmup_s=1.0 if quick else 3.0,
            occluders=occluders,
            camera_fps=None,
        )
        # The same video played like the ZED 2 at HD720@60: what a live camera leaves the detector.
        camera = None if quick else measure(video, duration_s=10.0, warmup_s=2.0, occluders=occluders, camera_fps=60.0)
        # What the crops add: every pass full-frame (at 640x384).
        full_only = (
            None
            if quick
            else measure(
                video, duration_s=10.0, warmup_s=2.0, occluders={**occluders, "crop_size_px": 0}, camera_fps=None
            )
        )
    return {
        **results,
        **quality,
        "camera_60fps": camera,
        "full_frame_only": full_only,
        "targets": {"fingertip_hz": 30.0, "occluder_hz": 15.0},
        "setup": {
            "resolution": f"{WIDTH}x{HEIGHT}",
            "video_frames": frames,
            "constant_depth_m": 0.6,
            **occluders,
            "cpus": os.cpu_count(),
            "machine": platform.machine(),
            "load_average_1min": os.getloadavg()[0],
            "quick": quick,
        },
    }
