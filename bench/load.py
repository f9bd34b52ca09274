"""``laif bench load``: the robot PC's whole load on this machine, and what perception beside it costs.

The simulated cell (robot bridge, fusion, viewpoint, perception's simulated
camera, the router) runs active repetitions as ``laif demo`` does, with the
recorder writing the session and its Foxglove scene and ``laif viz`` serving
the live scene to a connected Foxglove WebSocket client, all on this
machine. The bridge's loop runs as the deployment runs it: at SCHED_FIFO
priority 80 on the last CPU where permitted (the systemd units allow it,
``LimitRTPRIO``; without the privilege it runs at normal priority and
``realtime`` says so), every other process at normal priority.

Top level: the loop's period error p99 (us) and overruns over the
repetitions, fusion's dropped ticks, capture to twist (leaving the
viewpoint, and applied by the bridge). ``with_perception`` repeats them with
the real perception service beside the cell (MediaPipe and YOLO on the
shared hand video, looped at 30 frames a second, in its own process: a lab
with one laptop) and adds its rates. It needs the ``perception`` extra and
``$LAIF_MODELS`` / ``$LAIF_MEDIA``; without them it says why it was left out.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from laif.bench.perception import scaled_video, shared_folder
from laif.bench.pipeline import TwistLatency, cpu_seconds
from laif.bench.viz import FoxgloveClient
from laif.common import keys
from laif.common.bus import free_loopback_port
from laif.common.messages import CameraTwistCommand
from laif.demo.run import CELL, DemoOptions, demo_plan, pipeline, run_repetition
from laif.services.robot_bridge.config import SERVICE_NAME as BRIDGE

EXPERIMENT = "no_occlusion"
#: The bridge's loop as the lab runs it (deploy/lab/robot_bridge.toml).
REALTIME_PRIORITY = 80
#: The perception worker's camera: the shared video played like a 30 fps camera at 1280x720.
CAMERA_FPS = 30.0


def _loop_scheduling() -> dict[str, str]:
    last_cpu = max(os.sched_getaffinity(0))
    return {
        "LAIF_ROBOT_BRIDGE__LOOP__REALTIME_PRIORITY": str(REALTIME_PRIORITY),
        "LAIF_ROBOT_BRIDGE__LOOP__CPU_AFFINITY": json.dumps([last_cpu]),
    }


def measure_cell(folder: Path, reps: int, duration_s: float) -> dict[str, Any]:
    """The cell's repetitions with the recorder (scene on) and laif viz with a client: the top-level figures."""
    options = DemoOptions(
        out=folder,
        reps=reps,
        experiments=(EXPERIMENT,),
        path_duration_s=duration_s,
        record=True,
        record_scene=True,
        viz_port=free_loopback_port(),
        service_env={"robot_bridge": _loop_scheduling()},
    )
    latency = TwistLatency()
    with pipeline(EXPERIMENT, options, lambda _m: None) as (launcher, operator, recorder):
        operator.bus.subscribe(keys.TWIST.key(CELL), CameraTwistCommand, latency.on_twist)
        client = FoxgloveClient(f"ws://127.0.0.1:{options.viz_port}")
        pids = {name: status.pid for name, status in launcher.processes.items() if status.pid is not None}
        try:
            before = operator.status(BRIDGE).details
            cpu = {name: cpu_seconds(pid) for name, pid in pids.items()}
            bench_cpu = time.process_time()
            started = time.monotonic()
            client.counting.set()
            for rep in range(1, reps + 1):
                run_repetition(EXPERIMENT, rep, operator, recorder, demo_plan(rep, options), lambda _m: None)
            client.counting.clear()
            wall_s = time.monotonic() - started
            bench_cpu = time.process_time() - bench_cpu
            cpu = {name: cpu_seconds(pid) - cpu[name] for name, pid in pids.items()}
            bridge = operator.status(BRIDGE).details
            fusion = operator.status(keys.Service.FUSION).details
        finally:
            client.close()
    twists = np.array(latency.latencies_ms)
    return {
        "loop_period_error_us_p99": bridge["period_error_us_p99"],
        "loop_period_error_us_max": bridge["period_error_us_max"],
        "overruns": bridge["overruns"] - before["overruns"],
        "loop_cycles": bridge["cycles"] - before["cycles"],
        "dropped_ticks": int(fusion["ticks_later_than_max_lag"]),
        "observation_to_twist_ms_p50": float(np.percentile(twists, 50)),
        "observation_to_twist_ms_p99": float(np.percentile(twists, 99)),
        "observation_to_applied_twist_ms_p50": bridge["capture_to_applied_twist_ms_p50"],
        "observation_to_applied_twist_ms_p99": bridge["capture_to_applied_twist_ms_p99"],
        "fusion_tick_lag_ms_p99": fusion["tick_lag_ms_p99"],
        "realtime": bridge.get("realtime_priority") is not None,
        "viz_messages_per_s": {topic: count / wall_s for topic, count in sorted(client.counts.items())},
        # The recorder and the viz client run in this benchmark's process.
        "cpu_percent": {
            **{name: 100.0 * seconds / wall_s for name, seconds in cpu.items()},
            "recorder_and_client": 100.0 * bench_cpu / wall_s,
        },
        "window_s": wall_s,
    }


def _perception_worker() -> None:
    """``python -m laif.bench.load --perception VIDEO``: the perception service on the looped video; prints
    ``ready`` when its measured window opens and, when stdin closes, its figures as JSON."""
    from laif.bench.perception import measure

    results = measure(
        Path(sys.argv[2]),
        duration_s=0.0,
        warmup_s=2.0,
        occluders={"rate_hz": 20.0, "crop_size_px": 320, "full_frame_period_s": 0.5},
        camera_fps=CAMERA_FPS,
        window=sys.stdin.read,
        on_ready=lambda: print("ready", flush=True),
    )
    print(json.dumps(results), flush=True)


def measure_with_perception(folder: Path, reps: int, duration_s: float) -> dict[str, Any]:
    """The cell's figures with the perception worker running beside it, and its rates."""
    media = shared_folder("LAIF_MEDIA", "media")
    models = shared_folder("LAIF_MODELS", "models")
    video = media / "hand_landmarker_test_video.mp4"
    try:
        import cv2  # noqa: F401
        import mediapipe  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"the perception extra is not installed ({exc.name})"}
    if not video.is_file() or not models.is_dir():
        return {"skipped": f"no {video} or no {models} (set LAIF_MEDIA and LAIF_MODELS)"}
    folder.mkdir(parents=True, exist_ok=True)
    scaled, _ = scaled_video(video, folder / "hands_1280x720.mp4")
    worker = subprocess.Popen(
        [sys.executable, "-m", "laif.bench.load", "--perception", str(scaled)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "LAIF_MODELS": str(models)},
    )
    try:
        assert worker.stdout is not None and worker.stdin is not None
        if worker.stdout.readline().strip() != "ready":
            raise RuntimeError("the perception worker stopped before it was ready (see its log above)")
        began = cpu_seconds(worker.pid)
        cell = measure_cell(folder / "cell", reps, duration_s)
        perception_cpu = cpu_seconds(worker.pid) - began
        worker.stdin.close()
        rates = json.loads(worker.stdout.readline())
    finally:
        if worker.poll() is None:
            worker.terminate()
        worker.wait(timeout=30)
    cell["cpu_percent"]["perception_video"] = 100.0 * perception_cpu / cell["window_s"]
    return {
        **cell,
        "perception": {
            key: rates[key]
            for key in (
                "fingertip_hz",
                "occluder_hz",
                "frame_to_publish_ms_p50",
                "frame_to_publish_ms_p99",
                "detection_rate",
            )
        },
    }


def run(quick: bool = False) -> dict[str, Any]:
    reps, duration_s = (1, 3.0) if quick else (2, 8.0)
    with tempfile.TemporaryDirectory(prefix="laif-bench-load-") as folder:
        alone = measure_cell(Path(folder) / "alone", reps, duration_s)
        beside = measure_with_perception(Path(folder) / "beside", reps, duration_s)
    return {
        **alone,
        "with_perception": beside,
        "targets": {"loop_period_error_us_p99": 300.0, "dropped_ticks": 0},
        "setup": {
            "cpus": os.cpu_count(),
            "repetitions": reps,
            "path_duration_s": duration_s,
            "realtime_priority": REALTIME_PRIORITY,
            "camera_fps": CAMERA_FPS,
            "quick": quick,
        },
    }


if __name__ == "__main__" and sys.argv[1:2] == ["--perception"]:
    _perception_worker()
