"""``laif bench messages``: encode + validated decode cost per message, and Zenoh latency through a router."""

from __future__ import annotations

import statistics
import threading
import time
from typing import Any

import numpy as np

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router
from laif.common.messages import Message, RobotState
from laif.common.samples import sample_messages

# Messages that are not part of a stream (fetched once per repetition) are reported apart.
LARGE = {"ModelRecord"}


def encode_decode_us(message: Message, repeats: int) -> float:
    """Median microseconds of ``decode(encode(message))`` over ``repeats`` batches of 50."""
    model = type(message)
    timings = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(50):
            model.decode(message.encode())
        timings.append((time.perf_counter() - start) / 50 * 1e6)
    return statistics.median(timings)


def zenoh_latency_us(duration_s: float, rate_hz: float = 500.0) -> dict[str, float]:
    """One-way latency of robot-state messages published at ``rate_hz`` to a subscriber's callback.

    Publisher and subscriber are separate client sessions connected to an
    in-process router on loopback, so every message crosses the router.
    """
    endpoint = free_loopback_endpoint()
    template = sample_messages()["RobotState"]
    latencies_ns: list[int] = []
    received = threading.Event()
    client = ZenohSettings(mode="client", connect=[endpoint])
    key = keys.ROBOT_STATE.key("bench")

    def on_state(state: RobotState) -> None:
        latencies_ns.append(time.time_ns() - state.stamp_ns)
        received.set()

    with router([endpoint]), open_session(client) as pub_session, open_session(client) as sub_session:
        with Bus(sub_session, "bench") as sub_bus, Bus(pub_session, "bench") as pub_bus:
            sub_bus.subscribe(key, RobotState, on_state)
            publisher = pub_bus.publisher(key)
            # Let the subscription propagate through the router before measuring.
            deadline = time.monotonic() + 5.0
            while not received.is_set() and time.monotonic() < deadline:
                publisher.put(template.model_copy(update={"stamp_ns": time.time_ns()}))
                time.sleep(0.01)
            latencies_ns.clear()
            period = 1.0 / rate_hz
            count = int(duration_s * rate_hz)
            next_time = time.perf_counter()
            for _ in range(count):
                publisher.put(template.model_copy(update={"stamp_ns": time.time_ns()}))
                next_time += period
                delay = next_time - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            time.sleep(0.2)
    samples = np.array(latencies_ns, dtype=float) / 1e3
    return {
        "p50": float(np.percentile(samples, 50)),
        "p99": float(np.percentile(samples, 99)),
        "max": float(samples.max()),
        "sent": count,
        "received": int(samples.size),
        "rate_hz": rate_hz,
        "duration_s": duration_s,
    }


def run(quick: bool = False) -> dict[str, Any]:
    repeats = 20 if quick else 200
    samples = sample_messages()
    return {
        "encode_decode_us": {name: encode_decode_us(m, repeats) for name, m in samples.items() if name not in LARGE},
        "encode_decode_large_us": {
            f"{name}_4000_ticks": encode_decode_us(m, max(2, repeats // 50))
            for name, m in samples.items()
            if name in LARGE
        },
        "zenoh_latency_us": zenoh_latency_us(duration_s=2.0 if quick else 10.0),
    }
