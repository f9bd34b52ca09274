"""``laif bench pipeline``: latency, lag and CPU of the distributed simulated pipeline (deploy/sim.toml).

Runs the services as separate processes (the demo's launch), performs active
repetitions and measures: capture stamp of an observation to the first twist
computed from it leaving the viewpoint service and to the bridge's first cycle
applying it, how far fusion's tick grid
runs behind real time, ticks fused more than ``max_lag_s`` (50 ms) behind real
time (``dropped_ticks``), and each service's CPU use during the repetitions.

Beside it, in this process, the cost of one fusion tick aligned against on the
clock (``aligned_over_clock_tick_cost``): the same repetition of the simulated
person, seen by a fixed camera at 30 Hz, fused as the service does it (each
observation added when it arrives, the tick grid advanced every 5 ms to 30 ms
behind, until the operator's stop after the last observation), with
repetition 1's model as the prior, one way and the other in turn.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from laif.common import keys
from laif.common.geometry import matrix_to_quat_wxyz
from laif.common.human import HumanSettings, demonstrations
from laif.common.messages import CameraTwistCommand, FingertipObservation, ModelRecord
from laif.common.model import prior_for
from laif.common.observation import seen_fingertip
from laif.common.pose_history import PoseHistory
from laif.common.reference import DEFAULT_STARTS, PIVOT_M, ZED2_HD720_PINHOLE
from laif.common.repetition import CameraMount, RepetitionFusion, RepetitionSettings, camera_pose_lookup
from laif.common.repetition.offline import START_NS, ObservedRepetition, fuse_repetition
from laif.common.scene import SIMULATED_NOISE, TablePath, view_fingertip
from laif.demo.run import CELL, DemoOptions, demo_plan, pipeline, run_repetition
from laif.services.robot_bridge.config import SERVICE_NAME as BRIDGE

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process and its reaped children so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(value) for value in fields[11:15]) / CLOCK_TICKS


class TwistLatency:
    """Capture-to-twist latency of the first twist computed from each observation."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.seen: set[int] = set()
        self.latencies_ms: list[float] = []

    def on_twist(self, twist: CameraTwistCommand) -> None:
        if twist.source_stamp_ns == 0:
            return
        with self.lock:
            if twist.source_stamp_ns in self.seen:
                return
            self.seen.add(twist.source_stamp_ns)
            self.latencies_ms.append((twist.stamp_ns - twist.source_stamp_ns) / 1e6)


class _TickCost:
    """Two repetitions of the simulated person seen by a fixed camera; repetition 1 trained, repetition 2 to
    fuse tick by tick as the service does."""

    step_ns, lag_ns, latency_ns = 5_000_000, 30_000_000, 8_000_000

    def __init__(self) -> None:
        people = demonstrations(
            TablePath(duration_s=4.0), HumanSettings(kind="variable"), 2, np.random.default_rng([0, 1])
        )
        self.position, rotation = DEFAULT_STARTS[0].pose(np.array(PIVOT_M))
        self.quat = matrix_to_quat_wxyz(rotation)
        rng = np.random.default_rng(0)
        # The operator ends it (the end rules, which differ on the clock, would fuse other ticks).
        self.settings = RepetitionSettings(
            cameras=[CameraMount(name="camera")], end={"at_model_duration": False, "on_data": False, "hand_lost_s": 0.0}
        )
        seen = []
        for person in people:
            t = np.arange(0.0, person.duration_s, 1 / 30)
            views = [
                view_fingertip(p, self.position, rotation, ZED2_HD720_PINHOLE, SIMULATED_NOISE, rng)
                for p in person.position(t)
            ]
            kept = [(ti, v) for ti, v in zip(t, views, strict=True) if v.pixel is not None]
            seen.append([(float(ti), v.pixel, float(v.depth_m)) for ti, v in kept])
        first = seen[0]
        self.model: ModelRecord = fuse_repetition(
            ObservedRepetition(
                np.array([o[0] for o in first]),
                np.array([o[1] for o in first]),
                np.array([o[2] for o in first]),
                np.tile(self.position, (len(first), 1)),
                np.tile(self.quat, (len(first), 1)),
                ZED2_HD720_PINHOLE,
            ),
            settings=self.settings,
        )
        self.observations: list[FingertipObservation] = [
            seen_fingertip(
                (float(pixel[0]), float(pixel[1])),
                depth,
                ZED2_HD720_PINHOLE,
                stamp_ns=START_NS + int(round(t_s * 1e9)),
                frame_id="camera_optical",
                camera="camera",
                seq=seq,
            )
            for seq, (t_s, pixel, depth) in enumerate(seen[1])
        ]

    def us_per_tick(self, align: bool) -> float:
        """CPU time of the tick grid's advances over repetition 2, per fused tick (this thread's: on a shared
        machine, wall time would count the other processes)."""
        settings = self.settings.model_copy(update={"align": align})
        robot = PoseHistory(capacity=4)
        robot.add(0, self.position, self.quat)
        robot.add(START_NS + 3_600 * 10**9, self.position, self.quat)
        fusion = RepetitionFusion(
            START_NS, prior_for(self.model, settings.model), settings, camera_pose_lookup(settings.cameras, robot)
        )
        waiting = list(self.observations)
        now, spent = START_NS, 0.0
        while waiting and fusion.end_tick is None:
            now += self.step_ns
            while waiting and waiting[0].stamp_ns + self.latency_ns <= now:
                fusion.add(waiting.pop(0))
            began = time.thread_time()
            fusion.advance(now - self.lag_ns)
            spent += time.thread_time() - began
        return 1e6 * spent / max(fusion.ticks, 1)


def tick_costs(rounds: int) -> dict[str, float]:
    """Median cost of one fusion tick on the clock and aligned, us, measured in turn over ``rounds`` rounds
    (after one round unmeasured: the compiled kernels load), and their ratio."""
    cost = _TickCost()
    cost.us_per_tick(True), cost.us_per_tick(False)
    clock, aligned = [], []
    for _ in range(rounds):
        clock.append(cost.us_per_tick(False))
        aligned.append(cost.us_per_tick(True))
    return {
        "clock_tick_us": float(np.median(clock)),
        "aligned_tick_us": float(np.median(aligned)),
        "aligned_over_clock_tick_cost": float(np.median(np.array(aligned) / np.array(clock))),
    }


def run(quick: bool = False) -> dict[str, Any]:
    ticks = tick_costs(3 if quick else 9)
    with tempfile.TemporaryDirectory(prefix="laif-bench-pipeline-") as folder:
        options = DemoOptions(
            out=Path(folder), reps=2, experiments=("no_occlusion",), path_duration_s=3.0 if quick else 8.0
        )
        latency = TwistLatency()
        with pipeline("no_occlusion", options, lambda _m: None) as (launcher, operator, recorder):
            operator.bus.subscribe(keys.TWIST.key(CELL), CameraTwistCommand, latency.on_twist)
            pids = {name: status.pid for name, status in launcher.processes.items() if status.pid is not None}
            cpu = {name: 0.0 for name in pids}
            wall = 0.0
            lag_p99 = []
            for rep in range(1, options.reps + 1):
                before = {name: cpu_seconds(pid) for name, pid in pids.items()}
                started = time.monotonic()
                run_repetition("no_occlusion", rep, operator, recorder, demo_plan(rep, options), lambda _m: None)
                wall += time.monotonic() - started
                for name, pid in pids.items():
                    cpu[name] += cpu_seconds(pid) - before[name]
                status = operator.status(keys.Service.FUSION)
                lag_p99.append(status.details["tick_lag_ms_p99"])
                dropped = status.details["ticks_later_than_max_lag"]
            applied = operator.status(BRIDGE).details
            perception = operator.status(keys.Service.PERCEPTION).details
            viewpoint = operator.status(keys.Service.VIEWPOINT).details
    samples = np.array(latency.latencies_ms)
    return {
        **ticks,
        "observation_to_twist_ms_p50": float(np.percentile(samples, 50)),
        "observation_to_twist_ms_p99": float(np.percentile(samples, 99)),
        "observations_steered": int(samples.size),
        # To the first bridge cycle that applies it (the bridge's window of recent twists).
        "observation_to_applied_twist_ms_p50": applied["capture_to_applied_twist_ms_p50"],
        "observation_to_applied_twist_ms_p99": applied["capture_to_applied_twist_ms_p99"],
        # Where the time goes: the camera's capture to perception's put, and the viewpoint's step.
        "perception_capture_to_put_ms_p50": perception["frame_to_publish_ms_p50"],
        "viewpoint_step_ms_p50": viewpoint["step_us_p50"] / 1e3,
        "fusion_tick_lag_ms_p99": float(max(lag_p99)),
        "dropped_ticks": int(dropped),
        "cpu_percent": {name: 100.0 * seconds / wall for name, seconds in cpu.items()},
        "repetitions": options.reps,
        "path_duration_s": options.path_duration_s,
    }
