"""``laif viz``: the live 3-D view, a Foxglove WebSocket server fed over Zenoh.

A service of its own, so it can run on any machine of the cell (a laptop
beside the robot, the GPU box) and never burdens the robot PC's loop. It
subscribes to the cell's robot states, observations, estimates, events,
previews and (simulated) ground truth, turns them into the Foxglove scene of
:mod:`laif.viz.scene` and logs that to a foxglove-sdk WebSocket server: open
``ws://HOST:PORT`` in the Foxglove app (Open connection -> Foxglove
WebSocket) with the layout ``deploy/foxglove/laif.json``.

Zenoh's callbacks only queue the messages (a bounded queue: when it is full
the oldest is dropped and counted, ``dropped_backlog``); one worker thread
builds the scene and logs it. A second thread fetches each trained model
from the model store (a query: never in a callback, and never holding up the
transforms) and queues it for the worker, so the next repetition's model
path is drawn. The status reports per channel the messages logged and the rate over
the last seconds (``published_hz``), and the latency from a robot state's
stamp to its transforms leaving for the clients (``latency_ms_p50``). A
client's disconnect is one INFO line of the log (:mod:`laif.viz.disconnects`).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from typing import Any

import foxglove
from pydantic import Field

from laif.common import keys
from laif.common.bus import QueryFailed
from laif.common.errors import SettingsError
from laif.common.messages import (
    CompressedImage,
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    Message,
    ModelRecord,
    RepetitionEvent,
    RobotState,
)
from laif.common.service import Service, ServiceSettings
from laif.viz import topics
from laif.viz.disconnects import ClientDisconnects
from laif.viz.scene import Scene, SceneSettings, VizMessage, message_encoding, schema_of

RATE_WINDOW_S = 5.0
#: One per process: foxglove-sdk's loggers are the process's, whichever server logs.
DISCONNECTS = ClientDisconnects()


def viz_address(host: str, port: int) -> str:
    """The address to open in Foxglove for a server bound to ``host`` (a local or any-address bind: localhost)."""
    return f"ws://{'localhost' if host in ('0.0.0.0', '127.0.0.1', '::') else host}:{port}"


class VizSettings(ServiceSettings):
    """Settings of ``laif viz`` (TOML file plus ``LAIF_VIZ__...`` environment overrides)."""

    host: str = Field(
        default="127.0.0.1", description="Address the WebSocket server binds; 0.0.0.0 to be seen from other machines."
    )
    port: int = Field(default=8765, ge=0, le=65535, description="WebSocket port (0: any free port).")
    camera: str = Field(
        default="cam0",
        pattern=r"^[A-Za-z0-9_.\-]+$",
        description="The eye-in-hand camera shown (perception's default name).",
    )
    backlog: int = Field(default=5000, ge=10, description="Messages queued for the scene before the oldest drop.")
    model_query_timeout_s: float = Field(default=2.0, gt=0)
    scene: SceneSettings = Field(default_factory=SceneSettings)


class VizService(Service[VizSettings]):
    name = "viz"
    settings_model = VizSettings

    def start(self) -> None:
        s, cell = self.settings, self.settings.cell
        self.scene = Scene(s.scene)
        self.inbox: queue.Queue[Message] = queue.Queue(maxsize=s.backlog)
        self.context = foxglove.Context()
        self.channels: dict[topics.VizTopic, foxglove.Channel] = {}
        self.server: foxglove.WebSocketServer | None = None  # shutdown() closes what start() got to
        DISCONNECTS.install()
        try:
            self.server = foxglove.start_server(name=f"laif {cell}", host=s.host, port=s.port, context=self.context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type for a busy or invalid address
            raise SettingsError(
                f"laif viz cannot serve on host={s.host!r} port={s.port} (settings viz.host, viz.port): {exc}"
            ) from None
        self.channels = {
            topic: foxglove.Channel(
                topic.topic, schema=schema_of(topic), message_encoding=message_encoding(topic), context=self.context
            )
            for topic in topics.VIZ_TOPICS
        }
        self.logged = {topic.topic: 0 for topic in topics.VIZ_TOPICS}
        self.log_times: dict[str, deque[float]] = {topic.topic: deque(maxlen=4000) for topic in topics.VIZ_TOPICS}
        self.latency_ms: deque[float] = deque(maxlen=2000)
        self.fetches: queue.Queue[tuple[str, int]] = queue.Queue()
        self.requested: set[tuple[str, int]] = set()
        self.lock = threading.Lock()
        for topic, model in (
            (keys.ROBOT_STATE.key(cell), RobotState),
            (keys.FINGERTIP.key(cell, camera=s.camera), FingertipObservation),
            (keys.GROUND_TRUTH.key(cell, camera=s.camera), GroundTruthPoint),
            (keys.PREVIEW.key(cell, camera=s.camera), CompressedImage),
            (keys.ESTIMATE.key(cell), FusionEstimate),
            (keys.REPETITION_EVENT.key(cell), RepetitionEvent),
        ):
            self.bus.subscribe(topic, model, self._enqueue)
        self.logger.info("live view on %s (Foxglove: Open connection -> Foxglove WebSocket)", self.address)

    @property
    def address(self) -> str:
        return viz_address(self.settings.host, self.server.port)

    def _enqueue(self, message: Message) -> None:
        """Zenoh's thread: queue, dropping the oldest when the worker falls behind."""
        while True:
            try:
                self.inbox.put_nowait(message)
                return
            except queue.Full:
                try:
                    self.inbox.get_nowait()
                    self.bus.counters.add("dropped_backlog")
                except queue.Empty:
                    pass

    def run(self, stop: threading.Event) -> None:
        fetcher = threading.Thread(target=self._fetch_models, args=(stop,), name="laif-viz-models", daemon=True)
        fetcher.start()
        while not stop.is_set():
            try:
                message = self.inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._show(message)
            except Exception:  # a bug drawing one message must not end the view
                self.bus.counters.add("handler_errors")
                self.logger.exception("drawing a %s failed", type(message).__name__)

    def _show(self, message: Message) -> None:
        for out in self.scene.on_message(message):
            self._log(out)
        if isinstance(message, RepetitionEvent) and message.event in ("started", "trained"):
            # The model of the next repetition: the one just trained, or (joining late) the previous one.
            repetition = message.repetition if message.event == "trained" else message.repetition - 1
            wanted = (message.skill, repetition)
            if repetition >= 1 and wanted not in self.requested:  # each model is fetched once
                self.requested.add(wanted)
                self.fetches.put(wanted)

    def _log(self, out: VizMessage) -> None:
        self.channels[out.topic].log(out.data, log_time=out.stamp_ns)
        now_ns = time.time_ns()
        with self.lock:
            self.logged[out.topic.topic] += 1
            self.log_times[out.topic.topic].append(time.monotonic())
            if out.topic is topics.TRANSFORMS:
                self.latency_ms.append((now_ns - out.stamp_ns) / 1e6)

    def _fetch_models(self, stop: threading.Event) -> None:
        """The model fetcher's thread: each requested model, from the store to the worker's queue."""
        while not stop.is_set():
            try:
                skill, repetition = self.fetches.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                records = self.bus.query(
                    keys.MODEL.key(self.settings.cell, skill=skill, repetition=repetition),
                    ModelRecord,
                    timeout_s=self.settings.model_query_timeout_s,
                )
            except QueryFailed as exc:
                self.bus.counters.add("model_fetch_failed")
                self.logger.warning("no model path for %s repetition %d: %s", skill, repetition + 1, exc)
                continue
            except Exception:  # e.g. the session closing under it: the view goes on without that path
                self.bus.counters.add("model_fetch_failed")
                self.logger.exception("fetching the model of %s repetition %d failed", skill, repetition)
                continue
            for record in records:
                self._enqueue(record)

    def status_details(self) -> dict[str, Any]:
        now = time.monotonic()
        with self.lock:
            logged = dict(self.logged)
            hz = {
                topic: sum(1 for t in times if now - t <= RATE_WINDOW_S) / RATE_WINDOW_S
                for topic, times in self.log_times.items()
            }
            latency = sorted(self.latency_ms)
        return {
            "address": self.address,
            "app_url": self.server.app_url(),
            "logged": logged,
            "published_hz": hz,
            "latency_ms_p50": latency[len(latency) // 2] if latency else None,
            "latency_ms_p99": latency[int(0.99 * (len(latency) - 1))] if latency else None,
            "backlog": self.inbox.qsize(),
            "models": self.scene.models,
        }

    def shutdown(self) -> None:
        for channel in self.channels.values():
            channel.close()
        if self.server is not None:
            self.server.stop()
