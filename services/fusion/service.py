"""The fusion service: repetition lifecycle, fusion per tick, DMP training and the model store over Zenoh.

Zenoh callbacks only queue inputs; one worker thread runs the tick grid a
little behind real time (``lag_s``, so observations that arrive after their
capture are still on time), trains the DMP when a repetition ends and saves
the model. Commands and model queries are answered from Zenoh's threads under
the service lock.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from laif.common import keys
from laif.common.bus import Selector
from laif.common.errors import InvalidMessage
from laif.common.geometry import FloatArray, quat_wxyz_to_matrix
from laif.common.messages import (
    CommandReply,
    FingertipObservation,
    FusionEstimate,
    Message,
    ModelRecord,
    RepetitionCommand,
    RepetitionEvent,
    RobotState,
    ServiceStatus,
)
from laif.common.model import Prior, first_prior, prior_from_record
from laif.common.pose_history import PoseHistory
from laif.common.service import Service, ServiceSettings
from laif.common.settings import CameraModelSettings, DmpSettings, ModelSettings
from laif.services.fusion.repetition import FusionSettingsCore, RepetitionFusion, train
from laif.services.fusion.store import MissingModel, ModelStore, StoreError


class CameraMount(BaseModel):
    """A camera whose observations are fused: on the robot (pose from the robot state) or fixed in the world."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(pattern=r"^[A-Za-z0-9_.\-]+$")
    mount: Literal["robot", "fixed"] = "robot"
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)


class FusionSettings(ServiceSettings):
    """Settings of ``laif fusion`` (TOML file plus ``LAIF_FUSION__...`` environment overrides)."""

    skill: str = Field(default="default", pattern=r"^[A-Za-z0-9_.\-]+$")
    store_dir: Path = Path("models")
    model: ModelSettings = Field(default_factory=ModelSettings)
    lag_s: float = Field(default=0.03, ge=0, description="How far behind real time the tick grid runs.")
    max_lag_s: float = Field(default=0.05, gt=0, description="A tick fused later than this missed real time.")
    max_observation_age_s: float = Field(default=0.2, gt=0, description="Oldest observation fused at a tick.")
    camera_model: CameraModelSettings = Field(default_factory=CameraModelSettings)
    cameras: list[CameraMount] = Field(default_factory=lambda: [CameraMount(name="camera")], min_length=1)
    dmp: DmpSettings = Field(default_factory=DmpSettings)
    publish_every_ticks: int = Field(default=10, ge=1)
    max_duration_s: float = Field(default=30.0, gt=0, description="End of a repetition without a model duration.")
    end_at_model_duration: bool = True
    hand_lost_timeout_s: float = Field(default=1.0, ge=0, description="0 disables the hand-lost end.")
    auto_start: bool = Field(default=False, description="Start when the hand is seen after a move to the start pose.")
    scene_centre_m: tuple[float, float, float] = (0.27, 0.15, 0.0)
    pose_wait_s: float = Field(
        default=0.25, ge=0,
        description="Ticks are fused only once a robot state past them has arrived (poses interpolated, never "
                    "extrapolated: deterministic replay), waiting at most this long for a silent robot; 0: no wait.")
    follow_events: bool = Field(
        default=False,
        description="Replay mode: start and stop repetitions at the stamps of the repetition events on the bus "
                    "(e.g. `laif replay`) and run the tick grid on the robot-state clock; commands are refused.")
    follow_delay_s: float = Field(default=1.0, ge=0,
                                  description="Replay mode: how far the tick grid stays behind the robot-state clock "
                                              "until the repetition's stop event has arrived.")
    clock_probe: list[str] = Field(
        default_factory=list,
        description="Services on other hosts (e.g. ['perception']) whose clock offset to this host is measured "
                    "from their status replies (NTP-like: remote stamp minus the middle of the round trip, best "
                    "of the recent probes) and reported in the status: observations are stamped at capture on "
                    "their host and fused with the robot pose at that stamp, so an offset is a pose error.")
    clock_probe_interval_s: float = Field(default=2.0, gt=0)
    max_clock_offset_ms: float = Field(default=2.0, gt=0, description="A larger measured offset is logged as an error.")


class _Running:
    """The repetition in progress."""

    def __init__(self, repetition: int, fusion: RepetitionFusion) -> None:
        self.repetition = repetition
        self.fusion = fusion
        self.stop_ns: int | None = None
        self.stop_reason = ""
        self.abort = False
        self.last_hand_ns: int | None = None
        self.published_tick = -1


class FusionService(Service[FusionSettings]):
    name: ClassVar[str] = "fusion"
    settings_model = FusionSettings

    def start(self) -> None:
        s, cell = self.settings, self.settings.cell
        self.store = ModelStore(s.store_dir)
        for problem in self.store.problems:
            self.logger.error("model store: %s", problem)
        self.running_marker = Path(s.store_dir) / f".running-{s.skill}.json"
        self.interrupted: list[int] = []
        self.clock_offsets: dict[str, dict[str, float]] = {}
        self._clock_samples: dict[str, deque[tuple[float, float, float]]] = {}
        self._probe_stop = threading.Event()
        self._prober: threading.Thread | None = None
        self.core = FusionSettingsCore(s.model.tick_s, s.max_observation_age_s, s.camera_model.covariance_settings())
        self.cameras = {c.name: c for c in s.cameras}
        self.poses = PoseHistory()
        self.lock = threading.Lock()
        self.running: _Running | None = None
        self.recent: deque[FingertipObservation] = deque(maxlen=64)
        self.armed = False
        self.robot_mode = ""
        self.lag_ms: list[float] = []
        self.late_ticks = 0
        # Determinism (see laif.recording): ticks wait for a robot state past them, and each repetition's
        # late arrivals are kept for the status queryable, so a recording can be re-fused offline.
        self.needs_poses = any(c.mount == "robot" for c in s.cameras)
        self.state_seen_ns: int | None = None
        self.newest_observation_ns = 0
        self.late_arrivals: dict[int, list[tuple[str, int, int, int]]] = {}
        self.follow_subscriber: Any = None
        if s.follow_events:
            self.poses = PoseHistory(capacity=60_000)  # a fast replay may run far ahead of the tick grid
            # One subscriber for states, observations and events, queued and handled in arrival order by the
            # worker between its steps: the robot-state clock never runs ahead of observations (or events) that
            # came before it, and Zenoh's delivery thread never waits for the service lock. Remote samples
            # only: this service's own events must not start or stop anything.
            self.follow_queue: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
            self.follow_subscriber = self.bus.session.declare_subscriber(
                f"laif/{cell}/**", lambda sample: self.follow_queue.put((str(sample.key_expr),
                                                                         sample.payload.to_bytes())),
                allowed_origin=zenoh.Locality.REMOTE)
        self.estimate_pub = self.bus.publisher(keys.ESTIMATE.key(cell), drop_when_congested=True)
        self.event_pub = self.bus.publisher(keys.REPETITION_EVENT.key(cell))
        if not s.follow_events:
            self.bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, self._on_state)
            self.bus.subscribe(keys.FINGERTIP.pattern(cell), FingertipObservation, self._on_observation)
        self.bus.queryable(keys.REPETITION_COMMAND.key(cell), RepetitionCommand, self._on_command)
        self.bus.queryable(keys.MODEL_INDEX.key(cell), None, lambda _r, _s: self.store.index())
        self.bus.queryable(keys.MODEL.pattern(cell), None, self._on_model_query)
        self._recover_interrupted()
        if s.clock_probe:
            self._prober = threading.Thread(target=self._probe_clocks, name="fusion-clock-probe", daemon=True)
            self._prober.start()

    # crash safety -----------------------------------------------------------------------------

    def _recover_interrupted(self) -> None:
        """A marker left by a process that died in a repetition: report that repetition aborted."""
        try:
            marker = json.loads(self.running_marker.read_text())
        except FileNotFoundError:
            return
        except (OSError, ValueError) as exc:
            self.logger.error("unreadable running-repetition marker %s (%s): removing it", self.running_marker, exc)
            self._clear_marker()
            return
        repetition = marker.get("repetition") if isinstance(marker, dict) else None
        if isinstance(repetition, int) and repetition in self.store.repetitions(self.settings.skill):
            self.logger.info("repetition %d of %s was stored before the previous process ended",
                             repetition, self.settings.skill)
        elif isinstance(repetition, int) and repetition >= 1:
            reason = (f"interrupted: the fusion service (pid {marker.get('pid')}) ended during the repetition; "
                      "nothing of it was stored")
            self.interrupted.append(repetition)
            self._event(time.time_ns(), repetition, "aborted", reason)
            self.logger.warning("repetition %d of %s was %s", repetition, self.settings.skill, reason)
        self._clear_marker()

    def _write_marker(self, repetition: int, start_ns: int) -> None:
        """Note the running repetition on disk (atomically), so a restart after a crash can report it."""
        temp = self.running_marker.with_name(self.running_marker.name + f".{os.getpid()}.tmp")
        try:
            temp.write_text(json.dumps({"skill": self.settings.skill, "repetition": repetition,
                                        "start_ns": start_ns, "pid": os.getpid()}))
            os.replace(temp, self.running_marker)
        except OSError as exc:
            self.logger.error("cannot write the running-repetition marker %s: %s", self.running_marker, exc)

    def _clear_marker(self) -> None:
        try:
            self.running_marker.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            self.logger.error("cannot remove the running-repetition marker %s: %s", self.running_marker, exc)

    # clock offsets ----------------------------------------------------------------------------

    def _probe_clocks(self) -> None:
        probes = 0
        # Quickly at first (a figure within seconds of the start), then every clock_probe_interval_s.
        while not self._probe_stop.wait(min(0.5, self.settings.clock_probe_interval_s) if probes < 8
                                        else self.settings.clock_probe_interval_s):
            probes += 1
            for service in self.settings.clock_probe:
                self.probe_clock(service)

    def probe_clock(self, service: str) -> None:
        """One NTP-like exchange with ``service``'s status queryable; keeps the best of the last 8."""
        key = keys.STATUS.key(self.settings.cell, service=service)
        sent = time.time_ns()
        try:
            # Dropped rather than queued behind a congested link (a cut cable to the other host): the probe
            # must never hold up this service's other traffic.
            replies = list(self.bus.session.get(key, timeout=1.0, congestion_control=zenoh.CongestionControl.DROP))
            received = time.time_ns()
            [status] = [ServiceStatus.decode(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
        except (zenoh.ZError, InvalidMessage, ValueError):
            self.bus.counters.add("clock_probe_failures")
            return
        rtt_ms = (received - sent) / 1e6
        offset_ms = (status.stamp_ns - (sent + received) / 2) / 1e6
        samples = self._clock_samples.setdefault(service, deque(maxlen=8))
        samples.append((rtt_ms, offset_ms, time.monotonic()))
        best_rtt, best_offset, _ = min(samples)
        self.clock_offsets[service] = {"offset_ms": best_offset, "uncertainty_ms": best_rtt / 2,
                                       "rtt_ms": best_rtt, "probes": len(samples)}
        if abs(best_offset) - best_rtt / 2 > self.settings.max_clock_offset_ms:
            self._warn_clock(service, best_offset, best_rtt / 2)

    def _warn_clock(self, service: str, offset_ms: float, uncertainty_ms: float) -> None:
        self.bus.counters.add("clock_offset_exceeded")
        self.logger.error("the clock of %s's host is %+.1f ms (+-%.1f) off this host's (more than %.1f ms): "
                          "observations are fused with the wrong robot pose; synchronise the clocks "
                          "(chrony/PTP, deploy/README.md)", service, offset_ms, uncertainty_ms,
                          self.settings.max_clock_offset_ms)

    # Zenoh threads -------------------------------------------------------------------------

    def _on_state(self, state: RobotState) -> None:
        self.poses.add(state.stamp_ns, np.array(state.camera_position_m), np.array(state.camera_quat_wxyz))
        self.state_seen_ns = time.monotonic_ns()
        if self.settings.follow_events:
            return
        if self.settings.auto_start and self.robot_mode == "moving" and state.mode != "moving":
            self.armed = True
            self.logger.info("start pose reached: the repetition starts when the hand is seen")
        self.robot_mode = state.mode

    def _on_observation(self, observation: FingertipObservation) -> None:
        if observation.camera not in self.cameras:
            self.bus.counters.add("unknown_camera")
            return
        self.newest_observation_ns = max(self.newest_observation_ns, observation.stamp_ns)
        with self.lock:
            if self.running is None and self.armed and observation.hand_detected:
                self.armed = False
                self._start_locked(observation.stamp_ns, "hand seen after reaching the start pose")
            if self.running is None:
                # The first ticks of the next repetition may use what was seen just before it started.
                self.recent.append(observation)
                return
            self.running.fusion.add(observation)
            if observation.hand_detected:
                self.running.last_hand_ns = max(self.running.last_hand_ns or 0, observation.stamp_ns)

    def _on_command(self, command: RepetitionCommand | None, _selector: Selector) -> CommandReply:
        assert command is not None
        if self.settings.follow_events:
            return self._reply(False, "this fusion service follows the repetition events on the bus "
                                      "(follow_events = true): commands are refused")
        with self.lock:
            if command.skill != self.settings.skill:
                return self._reply(False, f"this fusion service learns skill {self.settings.skill!r}, "
                                          f"not {command.skill!r}")
            if command.action == "start":
                if self.running is not None:
                    return self._reply(False, f"repetition {self.running.repetition} is already running")
                repetition = self._start_locked(time.time_ns(), "operator")
                return self._reply(True, f"started repetition {repetition}")
            if self.running is None:
                return self._reply(False, "no repetition is running")
            self.running.stop_ns = self.running.stop_ns or time.time_ns()
            self.running.abort = command.action == "abort"
            self.running.stop_reason = "operator " + command.action
            return self._reply(True, f"{command.action} repetition {self.running.repetition}")

    def _on_model_query(self, _request: Message | None, selector: Selector) -> ModelRecord:
        *_, skill, repetition = selector.key.split("/")
        if not repetition.isdigit():
            raise InvalidMessage("ModelQuery", "repetition", repetition, "must be a repetition number")
        try:
            return self.store.load(skill, int(repetition))
        except StoreError as exc:
            if isinstance(exc, MissingModel) or exc.path is None:
                # Not there, or not a valid skill name: the caller's mistake, answered as such (not a handler error).
                raise InvalidMessage("ModelQuery", "key", selector.key, exc.reason) from None
            raise

    # lifecycle ----------------------------------------------------------------------------

    def _start_locked(self, start_ns: int, reason: str) -> int:
        latest = self.store.latest(self.settings.skill)
        prior: Prior = first_prior(self.settings.model) if latest is None else prior_from_record(
            latest, self.settings.model)
        repetition = self.store.next_repetition(self.settings.skill)
        fusion = RepetitionFusion(start_ns, prior, self.core, self._pose_at, np.array(self.settings.scene_centre_m))
        for observation in self.recent:
            fusion.add(observation)
        self.recent.clear()
        self.running = _Running(repetition, fusion)
        self._write_marker(repetition, start_ns)
        self._event(start_ns, repetition, "started", reason)
        self.logger.info("repetition %d of %s started (%s)", repetition, self.settings.skill, reason)
        return repetition

    def _pose_at(self, camera: str, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        mount = self.cameras[camera]
        if mount.mount == "fixed":
            return np.array(mount.position_m), quat_wxyz_to_matrix(np.array(mount.quat_wxyz))
        return self.poses.at(stamp_ns)

    def _end_condition(self, running: _Running, now_ns: int) -> str | None:
        elapsed = (now_ns - running.fusion.start_ns) / 1e9
        duration = running.fusion.prior.duration_s
        if duration is not None and self.settings.end_at_model_duration and elapsed >= duration:
            return "model duration reached"
        if elapsed >= self.settings.max_duration_s:
            return "maximum duration reached"
        timeout = self.settings.hand_lost_timeout_s
        if timeout > 0 and running.last_hand_ns is not None and (now_ns - running.last_hand_ns) / 1e9 > timeout:
            return "hand lost"
        return None

    def _on_event(self, event: RepetitionEvent) -> None:
        """Replay mode: repetitions start and stop at the stamps of the (replayed) events.

        Only other sessions' events arrive here (the follow subscriber takes
        remote samples only); a "started" while running or a "stopped" when
        nothing runs is ignored.
        """
        if event.skill != self.settings.skill:
            return
        with self.lock:
            running = self.running
            if event.event == "started" and running is None:
                self._start_locked(event.stamp_ns, f"following repetition {event.repetition} of the recording")
            elif (event.event in ("stopped", "aborted") and running is not None and running.stop_ns is None
                  and event.stamp_ns >= running.fusion.start_ns):
                running.stop_ns, running.stop_reason = event.stamp_ns, event.reason
                running.abort = event.event == "aborted"  # never trained live: not here either

    def _handle_followed(self, limit: int) -> None:
        """Replay mode: robot states, fingertip observations and repetition events, in arrival order."""
        handlers: dict[Any, Any] = {keys.ROBOT_STATE: self._on_state, keys.FINGERTIP: self._on_observation,
                                    keys.REPETITION_EVENT: self._on_event}
        for _ in range(limit):
            try:
                key, payload = self.follow_queue.get_nowait()
            except queue.Empty:
                return
            topic = keys.topic_for_key(key)
            handler = handlers.get(topic)
            if handler is None or topic is None or topic.model is None:
                continue
            self.bus.counters.add("received")
            try:
                message = topic.model.decode(payload)
            except InvalidMessage as exc:
                self.bus.counters.add("invalid")
                self.logger.debug("dropped a message on %s: %s", key, exc)
                continue
            if topic is keys.REPETITION_EVENT:
                self.step(self.data_clock_ns())  # a repetition that is due to end ends before the next starts
            try:
                handler(message)
            except Exception:  # like Bus.subscribe: a handler bug drops the message, not the service
                self.bus.counters.add("handler_errors")
                self.logger.exception("handler for %s failed", key)

    def data_clock_ns(self) -> int:
        """Replay mode's clock: the newest robot-state stamp (the newest observation's without robot cameras)."""
        newest = self.poses.newest_stamp_ns() if self.needs_poses else self.newest_observation_ns
        return newest or 0

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.005):
            if self.settings.follow_events:
                self._handle_followed(2000)  # then a step: the grid advances between messages, in order
            self.step(self.data_clock_ns() if self.settings.follow_events else time.time_ns())

    def _pose_gate(self, horizon: int) -> int:
        """``horizon`` held back until a robot state newer than it has arrived (or the robot is silent)."""
        if not self.needs_poses or self.settings.pose_wait_s <= 0:
            return horizon
        newest = self.poses.newest_stamp_ns()
        if newest is not None and newest > horizon:
            return horizon
        seen = self.state_seen_ns
        if newest is None or seen is None or time.monotonic_ns() - seen > self.settings.pose_wait_s * 1e9:
            self.bus.counters.add("steps_without_robot_state")
            return horizon
        return newest - 1

    def step(self, now_ns: int) -> None:
        """Advance the running repetition to ``now - lag``; end and train it when its end has come."""
        with self.lock:
            running = self.running
            if running is None:
                return
            if running.stop_ns is None and not self.settings.follow_events:
                reason = self._end_condition(running, now_ns)
                if reason is not None:
                    running.stop_ns, running.stop_reason = now_ns, reason
            horizon = now_ns - int(self.settings.lag_s * 1e9)
            if self.settings.follow_events and running.stop_ns is None:
                horizon -= int(self.settings.follow_delay_s * 1e9)
            if running.stop_ns is not None:
                horizon = min(horizon, running.stop_ns)
            horizon = self._pose_gate(horizon)
            fusion = running.fusion
            first, end = fusion.advance(horizon)
            if end > first:
                self.lag_ms.append((now_ns - fusion.tick_stamp_ns(end - 1)) / 1e6)
                # Ticks fused later than the allowed lag missed real time (counted as dropped).
                behind_ns = now_ns - fusion.tick_stamps_ns(first, end)
                self.late_ticks += int(np.count_nonzero(behind_ns > self.settings.max_lag_s * 1e9))
                self._publish_estimates(running, first, end)
            if running.stop_ns is not None and horizon >= running.stop_ns:
                self.running = None
                self._finish(running, now_ns)

    def _publish_estimates(self, running: _Running, first: int, end: int) -> None:
        every = self.settings.publish_every_ticks
        newest_due = (end - 1) // every * every
        if newest_due < first or newest_due <= running.published_tick:
            return
        running.published_tick = newest_due
        estimate, P, x1, Q, measurements = running.fusion.latest()  # type: ignore[misc]
        self.estimate_pub.put(FusionEstimate(
            stamp_ns=running.fusion.tick_stamp_ns(end - 1), frame_id="base", skill=self.settings.skill,
            repetition=running.repetition, tick=end - 1, t_s=(end - 1) * self.settings.model.tick_s,
            position_m=tuple(estimate), covariance_m2=_rows(P), prediction_m=tuple(x1),
            model_covariance_m2=_rows(Q), measurements=measurements,
        ))

    def _finish(self, running: _Running, now_ns: int) -> None:
        self.late_arrivals[running.repetition] = list(running.fusion.late_arrivals)
        for old in sorted(self.late_arrivals)[:-32]:
            del self.late_arrivals[old]
        if running.abort or running.fusion.ticks < 2:
            reason = running.stop_reason if running.abort else f"{running.stop_reason}: too short to learn"
            self._clear_marker()
            self._event(now_ns, running.repetition, "aborted", reason)
            self.logger.warning("repetition %d aborted (%s)", running.repetition, reason)
            return
        # Stamped with the stop time (the end of the tick grid), not the wall clock: a recording of the
        # events says where the repetition ended, and the model record is reproducible bit for bit.
        stop_ns = running.stop_ns if running.stop_ns is not None else now_ns
        self._event(stop_ns, running.repetition, "stopped", running.stop_reason)
        t, estimate, P, measured = running.fusion.result()
        record = train(self.settings.skill, running.repetition, stop_ns, t, estimate, P, measured,
                       self.settings.dmp.config())
        self.store.save(record)
        self._clear_marker()
        self._event(time.time_ns(), running.repetition, "trained", running.stop_reason, record)
        self.logger.info("repetition %d trained: mean det P %.3g, max det P %.3g over %d ticks (%d measured)",
                         running.repetition, record.stats.mean_det_P, record.stats.max_det_P,
                         record.stats.ticks, record.stats.measured_ticks)

    def _event(self, stamp_ns: int, repetition: int, event: str, reason: str,
               record: ModelRecord | None = None) -> None:
        self.event_pub.put(RepetitionEvent(stamp_ns=stamp_ns, skill=self.settings.skill, repetition=repetition,
                                           event=event, reason=reason,  # type: ignore[arg-type]
                                           stats=None if record is None else record.stats))

    def _reply(self, ok: bool, message: str) -> CommandReply:
        (self.logger.info if ok else self.logger.warning)("command: %s", message)
        return CommandReply(stamp_ns=time.time_ns(), ok=ok, message=message)

    def shutdown(self) -> None:
        if getattr(self, "follow_subscriber", None) is not None:
            self.follow_subscriber.undeclare()
            self.follow_subscriber = None
        if hasattr(self, "_probe_stop"):
            self._probe_stop.set()
            if self._prober is not None:
                self._prober.join(timeout=2.0)
        with self.lock:
            if self.running is not None:
                self._event(time.time_ns(), self.running.repetition, "aborted", "service shutdown")
                self.running = None
                self._clear_marker()

    def status_details(self) -> dict[str, Any]:
        with self.lock:
            running = self.running
            lag = np.array(self.lag_ms[-5000:]) if self.lag_ms else np.zeros(1)
            return {
                "skill": self.settings.skill,
                "running_repetition": None if running is None else running.repetition,
                "ticks": None if running is None else running.fusion.ticks,
                "late_observations": None if running is None else running.fusion.late_observations,
                "stored": {skill: self.store.repetitions(skill) for skill in self.store.skills()},
                "store_problems": [str(p) for p in self.store.problems],
                "tick_lag_ms_p50": float(np.percentile(lag, 50)),
                "tick_lag_ms_p99": float(np.percentile(lag, 99)),
                "ticks_later_than_max_lag": self.late_ticks,
                # Per finished repetition: [camera, seq, stamp_ns, first tick that used it] of each observation
                # that arrived after a tick at or past its stamp was fused (laif refuse replays these).
                "late_arrivals": {str(rep): [list(a) for a in late] for rep, late in self.late_arrivals.items()},
                # Repetitions a previous process was running when it died (reported aborted at this start).
                "interrupted_repetitions": list(self.interrupted),
                # Capture age of the newest observation (a lost camera link shows here) and, per probed service,
                # the clock offset of its host to this one (positive: its clock is ahead).
                "newest_observation_age_s": ((time.time_ns() - self.newest_observation_ns) / 1e9
                                             if self.newest_observation_ns else None),
                "clock_offsets": dict(self.clock_offsets),
            }


def _rows(matrix: FloatArray) -> tuple[tuple[float, float, float], ...]:
    # Rounding in the batched solve leaves ~1e-19 asymmetry; the message demands symmetry.
    symmetric = 0.5 * (matrix + matrix.T)
    return tuple(tuple(row) for row in symmetric.tolist())  # type: ignore[return-value]
