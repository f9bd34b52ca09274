"""Hardening figures of ``laif bench faults`` (also ``laif bench hardening`` on its own).

Each case runs real services as separate processes against an in-process
Zenoh router on loopback, and judges them only by what they publish and
answer:

``readiness``   N cold starts of the robot bridge; a command sent the instant its liveliness token
                appears must be accepted (``readiness_refusals``, target 0)
``flood``       the loop's period error p99 while oversized (1 MB, 10 MB) and malformed payloads arrive
                at the twist and command keys, against the same bridge's quiet figure measured just
                before (``loop_period_error_us_p99_under_flood``, target within 2x of the quiet one)
``stale``       twists stamped in 1970, 100 years ahead and at 2^63-1 (``stale_twists_followed``, target 0)
``store``       fusion's model store failing and recovering (``store_failures_lost_models``, target 0)
``limits``      hostile twist sequences with loop stalls at the workspace faces
                (``limit_breach_mm_max`` <= 1 mm, ``frozen_at_limit_cycles`` 0)
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
import zenoh

from laif.bench.robot import REALTIME_PRIORITY
from laif.client.operator import OperatorClient, OperatorError
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.messages import CameraTwistCommand, RobotState
from laif.services.robot_bridge.config import SERVICE_NAME

CELL = "hardening"
#: Loop statistics window of the measured bridge, s: each phase's percentiles cover only that phase.
STATISTICS_WINDOW_S = 4.0
#: The robot bridge's Zenoh message-size limit in the deploy settings, bytes.
ROBOT_BRIDGE_MAX_MESSAGE_BYTES = 1024 * 1024


def _bridge_settings(folder: Path, endpoint: str) -> Path:
    path = folder / "robot_bridge.toml"
    # As deploy/*/robot_bridge.toml: Zenoh drops a message over 1 MiB before the bridge's Python sees it.
    path.write_text(
        tomli_w.dumps(
            {
                "cell": CELL,
                "log_level": "WARNING",
                "zenoh": {"connect": [endpoint], "max_message_size_bytes": ROBOT_BRIDGE_MAX_MESSAGE_BYTES},
                # As `laif bench robot` and a lab's robot PC: the loop on its own CPU at SCHED_FIFO (as root).
                "loop": {
                    "statistics_window_s": STATISTICS_WINDOW_S,
                    "realtime_priority": REALTIME_PRIORITY,
                    "cpu_affinity": [max(os.sched_getaffinity(0))],
                },
            }
        )
    )
    return path


@contextlib.contextmanager
def _bridge_process(settings: Path) -> Iterator[subprocess.Popen[bytes]]:
    """``laif robot-bridge`` as its own process; SIGTERM and reaped on exit."""
    process = subprocess.Popen(
        [sys.executable, "-m", "laif", "robot-bridge", "--config", str(settings)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(10.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def _wait_ready(operator: OperatorClient, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while SERVICE_NAME not in operator.alive(timeout_s=0.5):
        if time.monotonic() > deadline:
            raise RuntimeError(f"the robot bridge did not become ready within {timeout_s:.0f} s")


def readiness(operator: OperatorClient, settings: Path, cold_starts: int) -> dict[str, Any]:
    """Cold-start the bridge ``cold_starts`` times; send ``stop`` the instant its token appears."""
    bus = operator.bus
    appeared = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            appeared.set()

    token = keys.ALIVE.key(CELL, service=SERVICE_NAME)
    refusals: list[str] = []
    ready_s: list[float] = []
    bus.liveliness_subscriber(token, on_token, history=False)
    for _ in range(cold_starts):
        appeared.clear()
        began = time.monotonic()
        with _bridge_process(settings):
            if not appeared.wait(60.0):
                refusals.append("never became alive")
                continue
            ready_s.append(time.monotonic() - began)
            try:
                operator.stop_robot()
            except OperatorError as exc:
                refusals.append(exc.reason)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and SERVICE_NAME in operator.alive(timeout_s=0.5):
            time.sleep(0.05)
    return {
        "readiness_cold_starts": cold_starts,
        "readiness_refusals": len(refusals),
        "readiness_refusal_messages": sorted(set(refusals)),
        "cold_start_to_ready_s_p50": float(np.median(ready_s)) if ready_s else None,
        "cold_start_to_ready_s_max": max(ready_s) if ready_s else None,
    }


def _twist(stamp_ns: int) -> CameraTwistCommand:
    return CameraTwistCommand(
        stamp_ns=stamp_ns, frame_id="base", linear_m_s=(0.0, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.0), sender="bench"
    )


#: One flood round every this many seconds; a 10 MB payload every ``HUGE_EVERY`` rounds.
FLOOD_ROUND_S = 0.01
HUGE_EVERY = 10


def _hostile_payloads() -> tuple[bytes, list[bytes]]:
    """A 10 MB JSON array, and a round of smaller hostile payloads (1 MB, padded, malformed, loose types)."""
    valid = _twist(time.time_ns()).encode()
    return b"[" + b"0," * (5 * 1024 * 1024 - 1) + b"0]", [
        b"[" + b"0," * (512 * 1024 - 1) + b"0]",
        valid[:-1] + b" " * 2048 + b"}",  # a valid twist padded past its bound
        b"{" * 5000,
        b'{"stamp_ns": true}',
        valid.replace(b'"linear_m_s":[0.0', b'"linear_m_s":["0.05"'),
        b"\xff\xfe\x00",
        b"",
    ]


def flood(operator: OperatorClient, settings: Path, phase_s: float) -> dict[str, Any]:
    """The bridge's period error p99 over a quiet phase, then over a flood of hostile payloads."""
    bus = operator.bus
    twist_key, command_key = keys.TWIST.key(CELL), keys.ROBOT_COMMAND.key(CELL)
    with _bridge_process(settings):
        _wait_ready(operator)
        publisher = bus.publisher(twist_key)
        streaming = threading.Event()
        streaming.set()

        def stream() -> None:  # the viewpoint's 100 Hz twists keep the loop following, in both phases
            while streaming.is_set():
                publisher.put(_twist(time.time_ns()))
                time.sleep(0.01)

        streamer = threading.Thread(target=stream, daemon=True)
        streamer.start()
        try:
            time.sleep(phase_s)
            quiet = operator.status(SERVICE_NAME)
            huge, payloads = _hostile_payloads()
            sent = sent_bytes = rounds = 0
            began = time.monotonic()
            while time.monotonic() - began < phase_s:
                batch = payloads + ([huge] if rounds % HUGE_EVERY == 0 else [])
                for payload in batch:
                    bus.session.put(twist_key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                for payload in payloads[:3]:
                    with contextlib.suppress(zenoh.ZError):
                        list(bus.session.get(command_key, payload=payload, timeout=0.5))
                sent += len(batch) + 3
                sent_bytes += sum(map(len, batch)) + sum(map(len, payloads[:3]))
                rounds += 1
                time.sleep(max(0.0, began + rounds * FLOOD_ROUND_S - time.monotonic()))
            flood_s = time.monotonic() - began
            flooded = operator.status(SERVICE_NAME)
        finally:
            streaming.clear()
            streamer.join(1.0)
    quiet_p99 = quiet.details["period_error_us_p99"]
    flood_p99 = flooded.details["period_error_us_p99"]
    return {
        "loop_period_error_us_p99_quiet": quiet_p99,
        "loop_period_error_us_p99_under_flood": flood_p99,
        "loop_period_error_flood_ratio": flood_p99 / max(quiet_p99, 1.0),
        "flood_messages": sent,
        "flood_msgs_per_s": sent / flood_s,
        "flood_mb_per_s": sent_bytes / flood_s / 1e6,
        "flood_oversized_dropped": flooded.counters.get("oversized", 0) - quiet.counters.get("oversized", 0),
        "flood_invalid_dropped": flooded.counters.get("invalid", 0) - quiet.counters.get("invalid", 0),
        "flood_overruns": flooded.details["overruns"] - quiet.details["overruns"],
    }


def stale(operator: OperatorClient, settings: Path) -> dict[str, Any]:
    """Twists with unbelievable stamps (moving ones): how many the bridge followed."""
    bus = operator.bus
    moving: list[RobotState] = []
    bus.subscribe(
        keys.ROBOT_STATE.key(CELL),
        RobotState,
        lambda s: moving.append(s) if max(map(abs, s.joint_velocities_rad_s)) > 0.0 else None,
    )
    stamps = (1, time.time_ns() + 100 * 365 * 86_400 * 10**9, 2**63 - 1)
    sent = 0
    with _bridge_process(settings):
        _wait_ready(operator)
        before = operator.status(SERVICE_NAME).counters.get("stale_twists", 0)
        publisher = bus.publisher(keys.TWIST.key(CELL))
        for stamp_ns in stamps:
            twist = CameraTwistCommand(
                stamp_ns=stamp_ns,
                frame_id="base",
                linear_m_s=(0.0, 0.05, 0.0),
                angular_rad_s=(0.0, 0.0, 0.0),
                sender="bench",
            )
            for _ in range(50):
                publisher.put(twist)
                sent += 1
                time.sleep(0.01)
        time.sleep(0.3)
        refused = operator.status(SERVICE_NAME).counters.get("stale_twists", 0) - before
    return {
        "stale_twists_sent": sent,
        "stale_twists_refused": refused,
        "stale_twists_followed": sent - refused,
        "states_in_motion_during_stale_twists": len(moving),
    }


def run(quick: bool = False) -> dict[str, Any]:
    """Every hardening figure (see the module docstring)."""
    from laif.bench.store_faults import StoreFaultUnavailable, store_failure_figures
    from laif.bench.workspace_limits import hostile_twist_figures

    report: dict[str, Any] = {}
    endpoint = free_loopback_endpoint()
    with tempfile.TemporaryDirectory(prefix="laif-bench-hardening-") as folder, router([endpoint]):
        settings = _bridge_settings(Path(folder), endpoint)
        with open_session(ZenohSettings(connect=[endpoint])) as session, Bus(session, CELL) as bus:
            # The bridge answers within its loop's own 1 s wait; 3 s only bounds a reply lost on the way.
            operator = OperatorClient(bus, command_timeout_s=3.0)
            report |= readiness(operator, settings, cold_starts=3 if quick else 10)
            report |= flood(operator, settings, phase_s=STATISTICS_WINDOW_S + 1.0)
            report |= stale(operator, settings)
    try:
        report |= store_failure_figures()
    except StoreFaultUnavailable as exc:
        report["store_failures_skipped"] = str(exc)
    limits = hostile_twist_figures(seeds=5 if quick else 20)
    report |= {
        name if name.startswith("limit_") or name.startswith("frozen_") else f"limit_{name}": value
        for name, value in limits.items()
    }
    return report
