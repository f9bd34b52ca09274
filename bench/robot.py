"""``laif bench robot``: timing of the 2 ms robot loop (sim backend) under a twist stream through Zenoh.

The bridge runs in this process with the simulated UR5e, connected as a
client to an in-process router; a second session streams a slowly varying
camera twist (so the arm keeps moving without reaching a limit) and reads
the loop statistics from the bridge's status queryable at the end. The
loop thread asks for SCHED_FIFO on the last CPU, as on the robot PC.

Before that, the same pacer runs for a few seconds with no work on the same
CPU and priority (``host_*``): what the machine itself does to a 2 ms loop.
On a VM its stalls set a floor under ``overruns`` that no loop can beat, and
that floor moves with the host's load.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from typing import Any

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.messages import CameraTwistCommand, ServiceStatus
from laif.common.service import run_service
from laif.services.robot_bridge.backend import ClockPacer
from laif.services.robot_bridge.config import REFERENCE_STARTS, SERVICE_NAME, LoopSettings, RobotBridgeSettings
from laif.services.robot_bridge.loop import LoopStatistics, configure_loop_thread
from laif.services.robot_bridge.service import RobotBridgeService
from laif.services.robot_bridge.sim.config import SimBackendConfig

CELL = "bench"
REALTIME_PRIORITY = 80
TWIST_RATE_HZ = 100.0
#: Amplitudes of the twist stream, m/s and rad/s, and the period of its oscillation, s.
LINEAR_AMPLITUDE = 0.04
ANGULAR_AMPLITUDE = 0.1
OSCILLATION_PERIOD_S = 4.0


def bench_twist(t: float) -> CameraTwistCommand:
    """A zero-mean twist: the camera circles a few centimetres around its start pose."""
    phase = 2.0 * math.pi * t / OSCILLATION_PERIOD_S
    return CameraTwistCommand(
        stamp_ns=time.time_ns(),
        frame_id="base",
        linear_m_s=(
            LINEAR_AMPLITUDE * math.cos(phase),
            LINEAR_AMPLITUDE * math.sin(phase),
            0.5 * LINEAR_AMPLITUDE * math.sin(2.0 * phase),
        ),
        angular_rad_s=(0.0, 0.0, ANGULAR_AMPLITUDE * math.cos(phase)),
        sender="bench",
    )


def stream_twists(bus: Bus, duration_s: float) -> int:
    """Publish :func:`bench_twist` at :data:`TWIST_RATE_HZ` for ``duration_s``; returns the count sent."""
    publisher = bus.publisher(keys.TWIST.key(CELL))
    period = 1.0 / TWIST_RATE_HZ
    start = time.perf_counter()
    deadline = start
    sent = 0
    while (now := time.perf_counter()) - start < duration_s:
        publisher.put(bench_twist(now - start))
        sent += 1
        deadline += period
        time.sleep(max(0.0, deadline - time.perf_counter()))
    return sent


def host_baseline(loop: LoopSettings, duration_s: float) -> dict[str, Any]:
    """Period figures of the sim backend's pacer doing nothing else, in a thread scheduled like the loop."""
    cycles = math.ceil(duration_s / loop.period_s)
    statistics = LoopStatistics(loop.period_s, cycles)

    def pace() -> None:
        configure_loop_thread(loop, logging.getLogger("bench.robot"))
        pacer = ClockPacer(loop.period_s, SimBackendConfig().spin_s)
        pacer.wait()  # sets the deadline grid; periods count from here
        previous = time.perf_counter()
        for _ in range(cycles):
            pacer.wait()
            now = time.perf_counter()
            statistics.record_period(now - previous)
            previous = now

    thread = threading.Thread(target=pace, name="host-baseline")
    thread.start()
    thread.join()
    figures = statistics.summary()
    return {
        "host_cycles": statistics.periods,
        "host_overruns": figures["overruns"],
        "host_overrun_fraction": figures["overruns"] / max(statistics.periods, 1),
        "host_period_error_us_p99": figures["period_error_us_p99"],
        "host_period_error_us_max": figures["period_error_us_max"],
    }


def run(quick: bool = False) -> dict[str, Any]:
    duration_s = 3.0 if quick else 30.0
    # As deployed on the robot PC: the loop thread pinned to the last CPU with SCHED_FIFO; without the
    # privileges for it the bridge warns and runs with normal scheduling (the output says which).
    last_cpu = max(os.sched_getaffinity(0))
    endpoint = free_loopback_endpoint()
    client = ZenohSettings(mode="client", connect=[endpoint])
    settings = RobotBridgeSettings(
        cell=CELL,
        log_level="WARNING",
        zenoh=client,
        start_joint_positions_rad=REFERENCE_STARTS[1],
        loop=LoopSettings(
            statistics_window_s=duration_s + 10.0, realtime_priority=REALTIME_PRIORITY, cpu_affinity=[last_cpu]
        ),
    )
    baseline = host_baseline(settings.loop, 1.0 if quick else 10.0)
    stop = threading.Event()
    with router([endpoint]), open_session(client) as session, Bus(session, CELL) as bus:
        first_state = threading.Event()
        # A subscriber keeps the state stream flowing through the router; it does not decode, since
        # in deployment the consumers are other processes and must not load this one.
        states = session.declare_subscriber(keys.ROBOT_STATE.key(CELL), lambda _sample: first_state.set())
        bridge = threading.Thread(target=run_service, args=(RobotBridgeService, settings, stop), name="robot-bridge")
        bridge.start()
        try:
            if not first_state.wait(10.0):
                raise RuntimeError("the robot bridge published no state within 10 s")
            sent = stream_twists(bus, duration_s)
            [status] = bus.query(keys.STATUS.key(CELL, service=SERVICE_NAME), ServiceStatus)
        finally:
            stop.set()
            bridge.join(5.0)
            states.undeclare()
    loop = status.details
    return {
        "cycles": loop["cycles"],
        "overruns": loop["overruns"],
        "overrun_fraction": loop["overruns"] / max(loop["cycles"], 1),
        "cycle_compute_us_p50": loop["cycle_compute_us_p50"],
        "cycle_compute_us_p99": loop["cycle_compute_us_p99"],
        "cycle_compute_us_max": loop["cycle_compute_us_max"],
        "period_error_us_p50": loop["period_error_us_p50"],
        "period_error_us_p99": loop["period_error_us_p99"],
        "period_error_us_max": loop["period_error_us_max"],
        "watchdog_trips": loop["watchdog_trips"],
        "realtime_priority": loop["realtime_priority"],
        "cpu_affinity": loop["cpu_affinity"],
        "active_limits": loop["active_limits"],
        "states_published": status.counters.get("published", 0),
        "twists_sent": sent,
        "twists_received": status.counters.get("received", 0),
        "duration_s": duration_s,
        **baseline,
    }
