"""``laif bench viz``: what the live view costs and how fresh it is, and what the export costs.

Runs the demo's no-occlusion experiment twice with the same seed, through the
real services (deploy/sim.toml): once with the view off (no ``laif viz``, no
scene in the recording) and once with it on (``laif viz`` launched as one
more service, a Foxglove WebSocket client connected and subscribed to every
channel, the recorder writing the scene live). Reports:

- ``viz_cpu_percent``: the ``laif viz`` process's CPU during the repetitions,
  percent of one core (target <= 25);
- ``viz_publish_hz``: per channel, messages the client received per second of
  repetition;
- ``live_latency_ms_p50`` / ``_p99``: a robot state's stamp to its
  FrameTransforms leaving the server (the viz service's own measure, over its
  last 2000 transforms), target p50 <= 50; ``client_latency_ms_p50`` / ``_p99``:
  to its arrival at the client (the server's log time is the state's stamp),
  which also counts the client's process: the demo's, busy recording;
- ``export_s_per_repetition``: ``laif record export-foxglove`` of the view-off
  recording, seconds per repetition;
- ``demo_off`` / ``demo_on``: the demo's own figures per repetition (mean det P,
  the learned and the live error) in both runs, so that "unchanged with the
  view on" can be read next to the run-to-run spread (the pipeline is not
  deterministic: the same seed gives different timings).
"""

from __future__ import annotations

import json
import struct
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from laif.bench.pipeline import cpu_seconds
from laif.common import keys
from laif.common.bus import free_loopback_port
from laif.demo.analysis import repetition_row
from laif.demo.run import DemoOptions, demo_plan, pipeline, run_repetition
from laif.viz.export import export_foxglove

EXPERIMENT = "no_occlusion"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01
ROWS = ("mean_det_P", "rms_error_m", "live_rms_error_m")


class FoxgloveClient:
    """A Foxglove WebSocket client (the protocol's JSON control and binary message frames) subscribed to every
    advertised channel; counts each channel's messages and the /tf frames' age on arrival."""

    def __init__(self, url: str) -> None:
        try:
            from websockets.sync.client import connect
        except ImportError:
            raise SystemExit("laif bench viz needs the websockets package: pip install 'laif[dev]'") from None
        self._socket = connect(url, subprotocols=SUBPROTOCOLS)  # type: ignore[arg-type]
        self.topics: dict[int, str] = {}
        self.counts: dict[str, int] = defaultdict(int)
        self.tf_age_ms: list[float] = []
        self.counting = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self._socket.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server went away: the run is over
                return
            if isinstance(frame, str):
                self._control(json.loads(frame))
            elif frame[0] == MESSAGE_DATA and self.counting.is_set():
                subscription, log_time_ns = struct.unpack_from("<IQ", frame, 1)
                topic = self.topics.get(subscription, "?")
                self.counts[topic] += 1
                if topic == "/tf":
                    self.tf_age_ms.append((time.time_ns() - log_time_ns) / 1e6)

    def _control(self, message: dict[str, Any]) -> None:
        if message.get("op") != "advertise":
            return
        subscriptions = []
        for channel in message["channels"]:
            subscription = len(self.topics) + 1
            self.topics[subscription] = channel["topic"]
            subscriptions.append({"id": subscription, "channelId": channel["id"]})
        self._socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._socket.close()


def run_demo(folder: Path, view: bool, reps: int, duration_s: float) -> dict[str, Any]:
    """One experiment; with ``view``: laif viz, a client and the recorder's live scene."""
    options = DemoOptions(
        out=folder,
        reps=reps,
        experiments=(EXPERIMENT,),
        path_duration_s=duration_s,
        record_scene=view,
        viz_port=free_loopback_port() if view else None,
    )
    rows, cpu_s, wall_s = [], 0.0, 0.0
    client = None
    with pipeline(EXPERIMENT, options, lambda _m: None) as (launcher, operator, recorder):
        if view:
            client = FoxgloveClient(f"ws://127.0.0.1:{options.viz_port}")
        pid = launcher.processes["viz"].pid if view else None
        try:
            for rep in range(1, reps + 1):
                before = cpu_seconds(pid) if pid is not None else 0.0
                started = time.monotonic()
                if client is not None:
                    client.counting.set()
                log = run_repetition(EXPERIMENT, rep, operator, recorder, demo_plan(rep, options), lambda _m: None)
                if client is not None:
                    client.counting.clear()
                wall_s += time.monotonic() - started
                if pid is not None:
                    cpu_s += cpu_seconds(pid) - before
                rows.append({key: repetition_row(EXPERIMENT, log, None)[key] for key in ROWS})
            viz_status = operator.status(keys.Service.VIZ).details if view else None
        finally:
            if client is not None:
                client.close()
    result: dict[str, Any] = {"rows": rows, "recording": folder / EXPERIMENT / "session.mcap"}
    if client is not None:
        result["viz_cpu_percent"] = 100.0 * cpu_s / wall_s
        result["viz_publish_hz"] = {topic: count / wall_s for topic, count in sorted(client.counts.items())}
        result["tf_age_ms"] = client.tf_age_ms
        result["server_latency_ms"] = (viz_status["latency_ms_p50"], viz_status["latency_ms_p99"])
    return result


def run(quick: bool = False) -> dict[str, Any]:
    reps, duration_s = (2, 3.0) if quick else (3, 8.0)
    with tempfile.TemporaryDirectory(prefix="laif-bench-viz-") as folder:
        off = run_demo(Path(folder) / "off", False, reps, duration_s)
        on = run_demo(Path(folder) / "on", True, reps, duration_s)
        started = time.perf_counter()
        export_foxglove(off["recording"], Path(folder) / "exported.mcap")
        export_s = time.perf_counter() - started
    ages = np.array(on["tf_age_ms"])
    return {
        "viz_cpu_percent": on["viz_cpu_percent"],
        "viz_publish_hz": on["viz_publish_hz"],
        "live_latency_ms_p50": on["server_latency_ms"][0],
        "live_latency_ms_p99": on["server_latency_ms"][1],
        "client_latency_ms_p50": float(np.percentile(ages, 50)) if ages.size else None,
        "client_latency_ms_p99": float(np.percentile(ages, 99)) if ages.size else None,
        "export_s_per_repetition": export_s / reps,
        "demo_off": off["rows"],
        "demo_on": on["rows"],
        "repetitions": reps,
        "path_duration_s": duration_s,
    }
