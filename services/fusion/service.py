"""The fusion service: repetition lifecycle, fusion per tick, DMP training and the model store over Zenoh.

Zenoh callbacks only queue inputs; one worker thread runs the tick grid a
little behind real time (``lag_s``, so observations that arrive after their
capture are still on time), trains the DMP when a repetition ends and saves
the model. Commands and model queries are answered from Zenoh's threads under
the service lock.

Readiness: everything the service needs is in :meth:`FusionService.start` --
the store opened, every file verified, the store proved writable by a real
write, the alignment's compiled kernels loaded, the subscriptions and
queryables declared, an interrupted repetition reported -- so it is ready
when ``start`` returns (``ready_on_start``).

Failures never end the service: a repetition too short to train
(:func:`~laif.common.repetition.min_training_ticks`) or one whose
processing raised is reported ``aborted`` with the reason; a model the store
cannot write is reported ``store_failed``, kept in memory and served as if
stored, listed in the status (``pending_writes``), and written again every
``store_retry_s`` and at every repetition end until the write succeeds.

The settings are in :mod:`~laif.services.fusion.settings`, the crash marker in
:mod:`~laif.services.fusion.marker`, replay follow mode's input in
:mod:`~laif.services.fusion.follow` and the clock probe in
:mod:`~laif.services.fusion.clock`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from laif.common import keys
from laif.common.bus import Bus, RateLimitedLog, Selector
from laif.common.errors import InvalidMessage, SettingsError
from laif.common.messages import (
    CommandReply,
    FingertipObservation,
    Message,
    ModelIndex,
    ModelRecord,
    ModelSummary,
    RepetitionCommand,
    RepetitionEvent,
    RepetitionProgress,
    RobotState,
    ServiceStatus,
)
from laif.common.model import Prior, prior_for
from laif.common.phase import PhaseModel
from laif.common.pose_history import PoseHistory
from laif.common.progress import CameraMotion, repetition_progress
from laif.common.repetition import (
    END_REASON_TEXT,
    NOTHING_RECORDED,
    RecordedDecisions,
    RepetitionFusion,
    camera_pose_lookup,
    compile_alignment,
    listed_decisions,
    min_training_ticks,
    phase_model_of,
)
from laif.common.service import Service
from laif.common.stamps import stamp_problem
from laif.services.fusion.clock import ClockProbe
from laif.services.fusion.follow import FollowedMessages
from laif.services.fusion.marker import RunningMarker
from laif.services.fusion.settings import FusionSettings
from laif.services.fusion.store import MissingModel, ModelStore, StoreError


class _Running:
    """The repetition in progress."""

    def __init__(self, repetition: int, fusion: RepetitionFusion, late: RecordedDecisions | None = None) -> None:
        self.repetition = repetition
        self.fusion = fusion
        # Follow mode: the recorded repetition's decisions (None: not recorded, decided here) and whether its
        # recorded stop has arrived (the live service never saw what arrived after it).
        self.late = late
        self.recorded_stop = False
        self.followed_repetition: int | None = None  # follow mode: the recording's number of this repetition
        self.motion = CameraMotion(fusion.start_ns)  # for the enough-repetitions cue
        self.stop_ns: int | None = None
        self.stop_reason = ""
        self.abort = False
        self.published_tick = -1


class _PendingWrite:
    """A trained model the store has not written yet (kept in memory and served meanwhile)."""

    def __init__(self, record: ModelRecord) -> None:
        self.record = record
        self.error = ""  # the newest failure's
        self.failed_attempts = 0
        self.since_s = time.monotonic()


class FusionService(Service[FusionSettings]):
    name: ClassVar[str] = keys.Service.FUSION
    settings_model = FusionSettings
    # Ready when start() returns: the store is then open, verified and writable, and every subscription and
    # queryable is declared (see the module docstring).
    ready_on_start: ClassVar[bool] = True

    def __init__(self, settings: FusionSettings, bus: Bus) -> None:
        super().__init__(settings, bus)
        # Everything shutdown() touches exists before start() runs: a start that fails half-way must end with
        # its own error, not an AttributeError of the cleanup.
        self.lock = threading.RLock()  # reentrant: a repetition's end, under the lock, retries pending writes
        self.running: _Running | None = None
        self.pending: dict[int, _PendingWrite] = {}
        self.store_failures = 0
        self.lost: list[int] = []
        self.followed: FollowedMessages | None = None
        self.replayed_status: dict[str, Any] | None = None  # follow mode: a recorded fusion status's details
        self.clock_probe = ClockProbe(settings, bus, self.logger)
        self._next_retry_s = 0.0
        self._last_worker_error_s = -float("inf")
        self.running_marker = RunningMarker(settings.store_dir, settings.skill, self.logger)

    def start(self) -> None:
        s, cell = self.settings, self.settings.cell
        self._warn = RateLimitedLog(self.logger)
        try:
            self.store = ModelStore(s.store_dir)
            # A real write now, rather than a PermissionError at the end of the first repetition.
            self.store.check_writable(s.skill)
        except StoreError as exc:
            where = exc.path if exc.path is not None else Path(s.store_dir).absolute()
            raise SettingsError(
                f"setting fusion.store_dir = {str(s.store_dir)!r}: the model store cannot be "
                f"written: {where}: {exc.reason}"
            ) from None
        for problem in self.store.problems:
            self.logger.error("model store: %s", problem)
        self.interrupted: list[int] = []
        self.min_ticks = min_training_ticks(s.dmp)
        if s.align:
            compile_alignment(s)
        self.cameras = {c.name for c in s.cameras}
        self.prepared: tuple[ModelRecord | None, Prior, PhaseModel | None] | None = None  # see _next_prior
        # A fast replay may run far ahead of the tick grid.
        self.poses = PoseHistory(capacity=60_000) if s.follow_events else PoseHistory()
        self.pose_at = camera_pose_lookup(s.cameras, self.poses)
        self.recent: deque[FingertipObservation] = deque(maxlen=64)
        self.armed = False
        self.robot_mode = ""
        self.lag_ms: list[float] = []
        self.late_ticks = 0
        # Determinism (see laif.recording): ticks wait for a robot state past them, and each repetition's
        # late arrivals and newest observation per camera are kept for the status queryable, so a recording
        # can be re-fused offline.
        self.needs_poses = any(c.mount == "robot" for c in s.cameras)
        self.state_seen_ns: int | None = None
        self.newest_observation_ns = 0
        self.late_arrivals: dict[int, list[tuple[str, int, int, int]]] = {}
        self.received_through_ns: dict[int, dict[str, int]] = {}
        if s.follow_events:
            self.followed = FollowedMessages(self.bus, cell, self.logger)
        self.estimate_pub = self.bus.publisher(keys.ESTIMATE.key(cell), drop_when_congested=True)
        self.event_pub = self.bus.publisher(keys.REPETITION_EVENT.key(cell))
        # Before anything can start a repetition: a start command answered first would write this process's
        # own marker, which the recovery would then report as an interrupted repetition.
        self._recover_interrupted()
        if not s.follow_events:
            self.bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, self._on_state)
            self.bus.subscribe(keys.FINGERTIP.pattern(cell), FingertipObservation, self._on_observation)
        self.bus.queryable(keys.REPETITION_COMMAND.key(cell), RepetitionCommand, self._on_command)
        self.bus.queryable(keys.MODEL_INDEX.key(cell), None, lambda _r, _s: self._index())
        self.bus.queryable(keys.MODEL.pattern(cell), None, self._on_model_query)
        if s.clock_probe:
            self.clock_probe.start()

    # crash safety -----------------------------------------------------------------------------

    def _recover_interrupted(self) -> None:
        """A marker left by a process that died in a repetition: report that repetition aborted."""
        marker = self.running_marker.read()
        if marker is None:
            return
        repetition = marker.get("repetition")
        stored = self.store.repetitions(self.settings.skill)
        if isinstance(repetition, int) and repetition in stored:
            self.logger.info(
                "repetition %d of %s was stored before the previous process ended", repetition, self.settings.skill
            )
        elif isinstance(repetition, int) and repetition >= 1:
            reason = (
                f"interrupted: the fusion service (pid {marker.get('pid')}) ended during the repetition; "
                "nothing of it was stored"
            )
            self.interrupted.append(repetition)
            self._event(time.time_ns(), repetition, "aborted", reason)
            self.logger.warning("repetition %d of %s was %s", repetition, self.settings.skill, reason)
        unstored = marker.get("unstored")
        for lost in unstored if isinstance(unstored, list) else []:
            if isinstance(lost, int) and lost >= 1 and lost not in stored:
                reason = (
                    f"lost: the fusion service (pid {marker.get('pid')}) ended before the store could write "
                    "the trained model"
                )
                self.lost.append(lost)
                self._event(time.time_ns(), lost, "aborted", reason)
                self.logger.error("repetition %d of %s was %s", lost, self.settings.skill, reason)
        self.running_marker.clear()

    def _update_marker(self) -> None:
        """Note the running repetition and the unstored models on disk (atomically), or remove the note.

        A restart after a crash reports them (see :meth:`_recover_interrupted`).
        """
        with self.lock:
            running, unstored = self.running, sorted(self.pending)
        if running is None and not unstored:
            self.running_marker.clear()
        else:
            self.running_marker.write(
                None if running is None else running.repetition,
                None if running is None else running.fusion.start_ns,
                unstored,
            )

    # Zenoh threads -------------------------------------------------------------------------

    def _on_state(self, state: RobotState) -> None:
        self.poses.add(state.stamp_ns, np.array(state.camera_position_m), np.array(state.camera_quat_wxyz))
        running = self.running
        if running is not None:
            running.motion.add(state.stamp_ns, np.array(state.camera_position_m), np.array(state.camera_quat_wxyz))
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
        problem = stamp_problem(
            observation.stamp_ns, self.settings.max_future_stamp_s, "max_future_stamp_s", future_only=True
        )
        if problem is not None:  # it would move the tick grid past real time
            self.bus.counters.add("future_observations")
            self._warn.warning("observation-stamp", f"refused an observation of {observation.camera}: {problem}")
            return
        self.newest_observation_ns = max(self.newest_observation_ns, observation.stamp_ns)
        with self.lock:
            if self.running is None and self.armed and observation.hand_detected:
                self.armed = False
                self._start_locked(observation.stamp_ns, "hand seen after reaching the start pose")
            first_tick = None if self.running is None else self._replayed_first_tick(self.running, observation)
            if self.running is None or first_tick is False:
                # The first ticks of the next repetition may use what was seen just before it started.
                self.recent.append(observation)
                return
            self.running.fusion.add(observation, first_tick=first_tick)

    @staticmethod
    def _replayed_first_tick(running: _Running, observation: FingertipObservation) -> int | None | bool:
        """The recorded decision for ``observation`` (follow mode; see ``RecordedDecisions``): its first tick,
        False when the live repetition never had it, None when there is none to replay (decided by the fusion)."""
        if running.late is None and not running.recorded_stop:
            return None
        first_tick = (running.late or NOTHING_RECORDED).first_tick(observation, running.recorded_stop)
        return False if first_tick is None else first_tick

    def _on_command(self, command: RepetitionCommand | None, _selector: Selector) -> CommandReply:
        assert command is not None
        if self.settings.follow_events:
            return self._reply(
                False,
                "this fusion service follows the repetition events on the bus "
                "(follow_events = true): commands are refused",
            )
        with self.lock:
            if command.skill != self.settings.skill:
                return self._reply(
                    False, f"this fusion service learns skill {self.settings.skill!r}, not {command.skill!r}"
                )
            if command.action == "start":
                if self.running is not None:
                    return self._reply(False, f"repetition {self.running.repetition} is already running")
                repetition = self._start_locked(time.time_ns(), "operator")
                return self._reply(True, f"started repetition {repetition}", repetition)
            if self.running is None:
                return self._reply(False, "no repetition is running")
            self.running.stop_ns = self.running.stop_ns or time.time_ns()
            self.running.abort = command.action == "abort"
            self.running.stop_reason = "operator " + command.action
            return self._reply(True, f"{command.action} repetition {self.running.repetition}", self.running.repetition)

    def _on_model_query(self, _request: Message | None, selector: Selector) -> ModelRecord:
        *_, skill, repetition = selector.key.split("/")
        if not repetition.isdigit():
            raise InvalidMessage("ModelQuery", "repetition", repetition, "must be a repetition number")
        with self.lock:
            pending = self.pending.get(int(repetition)) if skill == self.settings.skill else None
        if pending is not None:
            return pending.record  # trained, not yet written: the next repetition and the viewpoint need it now
        try:
            return self.store.load(skill, int(repetition))
        except StoreError as exc:
            if isinstance(exc, MissingModel) or exc.path is None:
                # Not there, or not a valid skill name: the caller's mistake, answered as such (not a handler error).
                raise InvalidMessage("ModelQuery", "key", selector.key, exc.reason) from None
            raise

    # lifecycle ----------------------------------------------------------------------------

    def _index(self) -> ModelIndex:
        """The store's listing plus the models waiting to be written (served all the same)."""
        index = self.store.index()
        listed = {(e.skill, e.repetition) for e in index.entries}
        with self.lock:
            # A model written just now may still be pending for a moment: listed once.
            waiting = [
                ModelSummary(skill=p.record.skill, repetition=p.record.repetition, stats=p.record.stats)
                for p in self.pending.values()
                if (p.record.skill, p.record.repetition) not in listed
            ]
        if not waiting:
            return index
        entries = sorted([*index.entries, *waiting], key=lambda e: (e.skill, e.repetition))
        return ModelIndex(stamp_ns=index.stamp_ns, entries=entries)

    def _latest_model(self) -> ModelRecord | None:
        """The newest model of the skill, stored or waiting to be written."""
        latest = self.store.latest(self.settings.skill)
        with self.lock:
            newest = max(self.pending, default=0)
            if newest and (latest is None or newest > latest.repetition):
                return self.pending[newest].record
        return latest

    def _next_prior(self) -> tuple[Prior, PhaseModel | None]:
        """The next repetition's prior and phase model, from the newest model: built once per model (after it
        was trained, or at the first start), so that a start does not wait for them."""
        latest = self._latest_model()
        if self.prepared is None or self.prepared[0] is not latest:
            prior = prior_for(latest, self.settings.model)
            self.prepared = (latest, prior, phase_model_of(prior, self.settings))
        return self.prepared[1], self.prepared[2]

    def _start_locked(self, start_ns: int, reason: str, late: RecordedDecisions | None = None) -> int:
        prior, phase_model = self._next_prior()
        repetition = max(self.store.next_repetition(self.settings.skill), max(self.pending, default=0) + 1)
        fusion = RepetitionFusion(start_ns, prior, self.settings, self.pose_at, phase_model)
        running = _Running(repetition, fusion, late)
        for observation in self.recent:
            first_tick = self._replayed_first_tick(running, observation)
            if first_tick is not False:
                fusion.add(observation, first_tick=first_tick)
        self.recent.clear()
        self.running = running
        self._update_marker()
        self._event(start_ns, repetition, "started", reason)
        self.logger.info("repetition %d of %s started (%s)", repetition, self.settings.skill, reason)
        return repetition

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
                # With the live run's late arrivals, if the recorded status listing them came before the start.
                details, self.replayed_status = self.replayed_status, None
                late = None if details is None else listed_decisions(details, self.settings.skill, event.repetition)
                self._start_locked(event.stamp_ns, f"following repetition {event.repetition} of the recording", late)
                assert self.running is not None
                self.running.followed_repetition = event.repetition
            elif (
                event.event in ("stopped", "aborted")
                and running is not None
                and event.stamp_ns >= running.fusion.start_ns
            ):
                running.recorded_stop = True
                if running.stop_ns is None:  # following, only the recorded event stops it
                    running.stop_ns, running.stop_reason = event.stamp_ns, event.reason
                    running.abort = event.event == "aborted"  # never trained live: not here either

    def _on_recorded_status(self, status: ServiceStatus) -> None:
        """Replay mode: a recorded fusion status (``laif replay`` republishes the one listing a repetition's late
        arrivals before that repetition starts): its decisions are applied instead of decided anew."""
        if status.service != keys.Service.FUSION:
            return
        with self.lock:
            running = self.running
            if (
                running is not None
                and running.late is None
                and running.followed_repetition is not None
                and not running.recorded_stop
            ):
                # It came after the start (another key's sample): it applies to what arrives from now on.
                running.late = listed_decisions(status.details, self.settings.skill, running.followed_repetition)
            self.replayed_status = dict(status.details)  # for the next start

    def _handle_followed(self, limit: int) -> None:
        """Replay mode: robot states, fingertip observations and repetition events, in arrival order."""
        assert self.followed is not None
        handlers: dict[keys.Topic, Callable[[Any], None]] = {
            keys.ROBOT_STATE: self._on_state,
            keys.FINGERTIP: self._on_observation,
            keys.REPETITION_EVENT: self._on_event,
            keys.STATUS: self._on_recorded_status,
        }
        # A repetition that is due to end ends before the next starts.
        self.followed.handle(limit, handlers, lambda: self.step(self.data_clock_ns()))

    def data_clock_ns(self) -> int:
        """Replay mode's clock: the newest robot-state stamp (the newest observation's without robot cameras)."""
        newest = self.poses.newest_stamp_ns() if self.needs_poses else self.newest_observation_ns
        return newest or 0

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.005):
            try:
                if self.settings.follow_events:
                    self._handle_followed(2000)  # then a step: the grid advances between messages, in order
                self.step(self.data_clock_ns() if self.settings.follow_events else time.time_ns())
            except Exception as exc:  # noqa: BLE001 - a bug or a bad input must cost one repetition, never the service
                self._abort_running_after_error(exc)
            if self.pending and time.monotonic() >= self._next_retry_s:
                self._retry_pending()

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
            horizon = now_ns - int(self.settings.lag_s * 1e9)
            if self.settings.follow_events and running.stop_ns is None:
                horizon -= int(self.settings.follow_delay_s * 1e9)
            if running.stop_ns is not None:
                horizon = min(horizon, running.stop_ns)
            horizon = self._pose_gate(horizon)
            fusion = running.fusion
            first, end = fusion.advance(horizon)
            if running.stop_ns is None and fusion.end_reason is not None and not self.settings.follow_events:
                # The data ended it: the stop is the tick at which it did (nothing after it was fused). Following,
                # the recorded stop is the stop (as in laif fuse): the live operator's stop may have come first,
                # while the data end, at an earlier tick, had not been fused yet; either way no tick after the
                # data end is fused.
                running.stop_ns = fusion.tick_stamp_ns(fusion.end_tick)  # type: ignore[arg-type]
                running.stop_reason = END_REASON_TEXT[fusion.end_reason]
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
        self.estimate_pub.put(running.fusion.estimate(self.settings.skill, running.repetition))

    def _finish(self, running: _Running, now_ns: int) -> None:
        """End ``running`` (already detached from ``self.running``): abort it, or train and store its model."""
        try:
            self._finish_repetition(running, now_ns)
        except Exception as exc:  # noqa: BLE001 - e.g. training raised: the repetition is lost, the service is not
            self._abort_after_error(running, exc)

    def _finish_repetition(self, running: _Running, now_ns: int) -> None:
        self.late_arrivals[running.repetition] = list(running.fusion.late_arrivals)
        self.received_through_ns[running.repetition] = dict(running.fusion.received_through_ns)
        for old in sorted(self.late_arrivals)[:-32]:
            del self.late_arrivals[old], self.received_through_ns[old]
        ticks = running.fusion.ticks
        if running.abort or ticks < self.min_ticks:
            tick_s = self.settings.model.tick_s
            reason = (
                running.stop_reason
                if running.abort
                else (
                    f"{running.stop_reason}: too short to learn: {ticks} ticks of {tick_s * 1e3:g} ms, training a DMP "
                    f"needs at least {self.min_ticks} ticks ({(self.min_ticks - 1) * tick_s:g} s)"
                )
            )
            self._update_marker()
            self._event(now_ns, running.repetition, "aborted", reason)
            self.logger.warning("repetition %d aborted (%s)", running.repetition, reason)
            return
        # Stamped with the stop time (the end of the tick grid), not the wall clock: a recording of the
        # events says where the repetition ended, and the model record is reproducible bit for bit.
        stop_ns = running.stop_ns if running.stop_ns is not None else now_ns
        self._event(stop_ns, running.repetition, "stopped", running.stop_reason)
        record = self._train(running, stop_ns)
        previous = self._latest_model()
        running.motion.stop_ns = stop_ns
        progress = repetition_progress(
            previous.stats if previous is not None and previous.repetition == running.repetition - 1 else None,
            record.stats,
            running.motion,
            self.settings.enough_size_improvement,
            self.settings.enough_skill_to_spread,
        )
        error = self._save(record)
        self._next_prior()
        self._update_marker()
        self._event(time.time_ns(), running.repetition, "trained", running.stop_reason, record, progress)
        self.logger.info(
            "repetition %d trained: mean det P %.3g, max det P %.3g over %d ticks (%d measured)%s",
            running.repetition,
            record.stats.mean_det_P,
            record.stats.max_det_P,
            record.stats.ticks,
            record.stats.measured_ticks,
            "; another repetition would add little" if progress.enough else "",
        )
        if error is not None:
            self._event(
                time.time_ns(),
                running.repetition,
                "store_failed",
                f"not stored; the model is kept in memory and served, and written again every "
                f"{self.settings.store_retry_s:g} s: {error}",
                record,
            )

    def _train(self, running: _Running, stop_ns: int) -> ModelRecord:
        return running.fusion.training_record(
            self.settings.skill, running.repetition, stop_ns, self.settings.dmp, self._history(running.repetition)
        )

    def _history(self, before: int) -> list[ModelRecord]:
        """The skill's models below repetition ``before``, stored or waiting to be written (the spread's
        evidence); none when the spread is not estimated."""
        if not self.settings.model.estimates_spread:
            return []
        records = {r.repetition: r for r in self.store.history(self.settings.skill, before)}
        with self.lock:
            records.update({rep: p.record for rep, p in self.pending.items() if rep < before})
        return [records[rep] for rep in sorted(records)]

    # failures -------------------------------------------------------------------------------

    def _abort_running_after_error(self, exc: Exception) -> None:
        """The worker's step raised: abort the running repetition (if any) with the error as the reason."""
        with self.lock:
            running, self.running = self.running, None
        if running is not None:
            self._abort_after_error(running, exc)
            return
        self.bus.counters.add("worker_errors")
        now = time.monotonic()
        if now - self._last_worker_error_s >= 5.0:  # the same bug every 5 ms must not flood the log
            self._last_worker_error_s = now
            self.logger.exception("the fusion worker failed outside a repetition (continuing)")

    def _abort_after_error(self, running: _Running, exc: Exception) -> None:
        """Report ``running`` aborted because its processing raised ``exc`` (called in the except block)."""
        self.bus.counters.add("worker_errors")
        reason = f"internal error: {type(exc).__name__}: {exc}"
        self.logger.exception("repetition %d aborted (%s)", running.repetition, reason)
        try:
            self._update_marker()
            self._event(time.time_ns(), running.repetition, "aborted", reason)
        except Exception:  # e.g. the session is closing: the log above already says what happened
            self.logger.exception("cannot report repetition %d aborted", running.repetition)

    def _save(self, record: ModelRecord) -> str | None:
        """Store ``record`` after the older unwritten models; on failure it stays pending: the reason."""
        with self.lock:
            self.pending[record.repetition] = _PendingWrite(record)
        self._retry_pending()
        with self.lock:
            pending = self.pending.get(record.repetition)
        return None if pending is None else pending.error

    def _retry_pending(self) -> None:
        """Write the models waiting for the store, oldest first (so the store fills in repetition order); the
        ones that fail stay pending, served and written again every ``store_retry_s``."""
        with self.lock:
            waiting = sorted(self.pending.items())
            self._next_retry_s = time.monotonic() + self.settings.store_retry_s
        stored = False
        for repetition, pending in waiting:
            try:
                self.store.save(pending.record)
            except StoreError as exc:
                with self.lock:
                    pending.failed_attempts += 1
                    pending.error = str(exc)
                    self.store_failures += 1
                self.bus.counters.add("store_failures")
                if pending.failed_attempts == 1:
                    self.logger.error(
                        "repetition %d: the trained model was not stored (%s); keeping it in memory "
                        "and writing it again every %g s",
                        repetition,
                        exc,
                        self.settings.store_retry_s,
                    )
                else:
                    self.logger.warning(
                        "repetition %d: still not stored after %d failed attempts (%s)",
                        repetition,
                        pending.failed_attempts,
                        exc,
                    )
                continue
            with self.lock:
                self.pending.pop(repetition, None)
            if pending.failed_attempts:
                stored = True
                self.logger.info("repetition %d: stored after %d failed attempts", repetition, pending.failed_attempts)
        if stored:
            self._update_marker()

    def _event(
        self,
        stamp_ns: int,
        repetition: int,
        event: str,
        reason: str,
        record: ModelRecord | None = None,
        progress: RepetitionProgress | None = None,
    ) -> None:
        if len(reason) > 512:  # the message's limit: a long OS error must not make the event itself fail
            reason = reason[:509] + "..."
        self.event_pub.put(
            RepetitionEvent(
                stamp_ns=stamp_ns,
                skill=self.settings.skill,
                repetition=repetition,
                event=event,  # type: ignore[arg-type]
                reason=reason,
                stats=None if record is None else record.stats,
                progress=progress,
            )
        )

    def _reply(self, ok: bool, message: str, repetition: int | None = None) -> CommandReply:
        (self.logger.info if ok else self.logger.warning)("command: %s", message)
        return CommandReply(stamp_ns=time.time_ns(), ok=ok, message=message, repetition=repetition)

    def shutdown(self) -> None:
        # Only what __init__ set up is assumed: this also runs after a start() that failed half-way.
        if self.followed is not None:
            self.followed.close()
            self.followed = None
        self.clock_probe.stop()
        with self.lock:
            running, self.running = self.running, None
        if running is not None:
            self._event(time.time_ns(), running.repetition, "aborted", "service shutdown")
        if self.pending:
            self._retry_pending()  # a last chance: the store may work again
        if self.pending:
            # The marker keeps their numbers: the next start reports them lost (if the marker could be written).
            self.logger.error("models of repetitions %s were never stored and are lost", sorted(self.pending))
        if running is not None or self.pending:
            self._update_marker()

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
                # Trained models the store could not write yet (served from memory, written again periodically),
                # every failed write so far, and models a previous process could not store before it ended.
                "pending_writes": [
                    {
                        "repetition": rep,
                        "failed_attempts": p.failed_attempts,
                        "error": p.error,
                        "pending_s": time.monotonic() - p.since_s,
                    }
                    for rep, p in sorted(self.pending.items())
                ],
                "store_failures": self.store_failures,
                "lost_repetitions": list(self.lost),
                "tick_lag_ms_p50": float(np.percentile(lag, 50)),
                "tick_lag_ms_p99": float(np.percentile(lag, 99)),
                "ticks_later_than_max_lag": self.late_ticks,
                # Per finished repetition: [camera, seq, stamp_ns, first tick that used it] of each observation
                # that arrived after a tick at or past its stamp was fused (laif fuse replays these).
                "late_arrivals": {str(rep): [list(a) for a in late] for rep, late in self.late_arrivals.items()},
                # Per finished repetition and camera: the capture stamp of the newest observation it received.
                "received_through_ns": {str(rep): through for rep, through in self.received_through_ns.items()},
                # Repetitions a previous process was running when it died (reported aborted at this start).
                "interrupted_repetitions": list(self.interrupted),
                # Capture age of the newest observation (a lost camera link shows here) and, per probed service,
                # the clock offset of its host to this one (positive: its clock is ahead).
                "newest_observation_age_s": (
                    (time.time_ns() - self.newest_observation_ns) / 1e9 if self.newest_observation_ns else None
                ),
                "clock_offsets": dict(self.clock_probe.offsets),
            }
