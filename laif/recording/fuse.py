"""``laif fuse FILE.mcap``: fusion and DMP training re-run offline on a recording, into a model store.

Inputs taken from the recording (cell from its ``laif.recording`` metadata):

- the fusion settings: the fusion service's status when the recording
  started (``laif.service.fusion`` metadata; else its first recorded status
  reply), or a TOML file given with ``--settings`` (overrides, e.g. another
  noise model);
- each repetition's start and stop: the stamps of the fusion's ``started``
  and ``stopped`` events (aborted repetitions were never trained: skipped);
- the robot states (camera poses, interpolated at each capture stamp) and the
  fingertip observations of the configured cameras;
- the late arrivals of each repetition (observations the live service got
  after it had fused a tick they belonged to), from the fusion status the
  recorder fetched after the repetition ended;
- the models the live store already held when the recording started (the
  prior of the first re-fused repetition) and the models the live run stored,
  to compare with.

Why the result is the live model bit for bit (same W, same P(t), same bytes)
-------------------------------------------------------------------------------
:class:`~laif.common.repetition.RepetitionFusion` (the code the live service runs) uses stamps only:
tick ``k`` is at ``start + k * tick``; at each tick the newest observation
captured at or before it (within the maximum age) is fused, with the camera
pose at its capture stamp. The live service adds two things that depend on
arrival, both of which the recording pins down: a tick is fused only once a
robot state newer than it has arrived (so the pose of every observation it
uses is interpolated between the same two states offline and live, never
extrapolated), and an observation that arrives after a tick at or past its
stamp was fused is used from the next unfused tick on -- the live service
lists these (``late_arrivals`` in its status) and the offline run applies the
same first tick. Which observations the live repetition received before it
ended is listed too (``received_through_ns``: per camera, the newest one's
stamp), not inferred from the recorder's arrival order around the stop. Start and stop are the events' stamps, the model record is
stamped with the stop, the prior of each repetition is the previous model read
back from the store (floats round-trip exactly through JSON), and the tick
grid, the fusion and the DMP fit are deterministic numpy code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource

from laif.common import keys
from laif.common.errors import SettingsError
from laif.common.messages import FingertipObservation, ModelRecord, RepetitionEvent, RobotState, ServiceStatus
from laif.common.model import prior_for
from laif.common.pose_history import PoseHistory
from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile, RecordedMessage
from laif.common.repetition import (
    NOTHING_RECORDED,
    RecordedDecisions,
    RepetitionFusion,
    camera_pose_lookup,
    listed_decisions,
)
from laif.common.service import load_settings
from laif.services.fusion.settings import FusionSettings
from laif.services.fusion.store import ModelStore


class FuseError(RecordingError):
    """``laif fuse`` cannot re-run fusion on a recording (names what is missing)."""


class _RecordedFusionSettings(FusionSettings):
    """Fusion settings exactly as recorded: no environment variable may change them."""

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)


@dataclass
class FusedRepetition:
    """The offline result of one recorded repetition."""

    repetition: int
    start_ns: int
    stop_ns: int
    outcome: str  # "trained", "aborted" (live aborted it: not re-fused), "too short", "no stop"
    reason: str = ""
    ticks: int = 0
    measured_ticks: int = 0
    observations: int = 0
    late_arrivals: int = 0
    late_arrivals_recorded: bool = False
    mean_det_P: float | None = None
    identical_to_live: bool | None = None  # None: the live model is not in the recording
    max_abs_diff_weights: float | None = None
    max_abs_diff_P: float | None = None
    # The record's fields (``dmp.<key>`` inside the DMP) that differ from the live model's.
    differing_fields: list[str] = field(default_factory=list)
    path: str | None = None
    seconds: float = 0.0


@dataclass
class FuseResult:
    store_dir: str
    cell: str
    skill: str
    settings_source: str
    seeded: list[int] = field(default_factory=list)
    repetitions: list[FusedRepetition] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def migrated_fusion_settings(recorded: dict[str, Any]) -> dict[str, Any]:
    """Fusion settings recorded by an earlier version, in this version's names.

    A recording from before alignment existed was fused on the clock. The ends that ran outside the repetition
    (``max_duration_s``, ``end_at_model_duration``, ``end_on_data``) are ``[end]``'s now; the wall-clock
    ``hand_lost_timeout_s`` is gone: where it ended a live repetition, the recorded stop says so.
    """
    values = {"align": False, **recorded}
    end = dict(values.get("end", {}))
    for old, new in (
        ("max_duration_s", "max_duration_s"),
        ("end_at_model_duration", "at_model_duration"),
        ("end_on_data", "on_data"),
    ):
        if old in values:
            end.setdefault(new, values.pop(old))
    values.pop("hand_lost_timeout_s", None)
    if end:
        values["end"] = end
    return values


def recorded_fusion_settings(file: McapFile, cell: str) -> tuple[dict[str, Any] | None, str]:
    """The fusion settings a recording carries (metadata, else the first status reply) and where they came from."""
    file.scan()
    metadata = file.metadata_dict("laif.service.fusion")
    if metadata is not None and "settings" in metadata:
        return json.loads(metadata["settings"]), "recorded (laif.service.fusion metadata)"
    for recorded, status in file.decoded([keys.STATUS.key(cell, service=keys.Service.FUSION)], kinds=("reply",)):
        assert isinstance(status, ServiceStatus)
        return dict(status.settings), f"recorded (fusion status at log time {recorded.log_time_ns})"
    return None, ""


def recording_cell(file: McapFile) -> str | None:
    file.scan()
    recording = file.metadata_dict("laif.recording") or {}
    if recording.get("cell") and "*" not in recording["cell"]:
        return recording["cell"]
    topics = {c.topic for c in file.channels.values()}
    cells = {cell for topic in topics if (cell := keys.cell_of(topic))}
    return cells.pop() if len(cells) == 1 else None


class RecordedLateArrivals:
    """Each recorded repetition's late arrivals: the fusion status reply the recorder fetched after it ended.

    Fed a recording's repetition events and fusion status replies in file order (:meth:`feed`, or :meth:`read`
    for a whole file), it pairs every repetition -- known by its cell and the log time of its ``started``
    event -- with the first fusion status reply after its ``stopped`` (or ``aborted``) event that lists it
    (and notes that stop: :attr:`stops`).
    ``laif fuse`` applies these decisions offline and ``laif replay`` republishes the status before the
    repetition's ``started`` event, for a fusion service in follow mode to apply them live: both through
    :class:`~laif.common.repetition.RecordedDecisions`.
    """

    def __init__(self) -> None:
        self.statuses: dict[tuple[str, int], tuple[RecordedMessage, ServiceStatus]] = {}
        # (cell, started log time) -> the repetition's recorded stop: (its stamp, the log time of its event)
        self.stops: dict[tuple[str, int], tuple[int, int]] = {}
        self._open: dict[tuple[str, str, int], int] = {}  # (cell, skill, repetition) -> started log time
        self._ended: list[tuple[str, str, int, int]] = []  # ended, no status listing them yet

    @classmethod
    def read(cls, file: McapFile) -> RecordedLateArrivals:
        paired = cls()
        for recorded, message in file.decoded([keys.REPETITION_EVENT.pattern(), keys.STATUS.pattern()]):
            paired.feed(recorded, message)
        return paired

    def feed(self, recorded: RecordedMessage, message: object) -> None:
        cell = keys.cell_of(recorded.topic)
        if isinstance(message, RepetitionEvent) and recorded.topic == keys.REPETITION_EVENT.key(cell):
            if message.event == "started":
                self._open[(cell, message.skill, message.repetition)] = recorded.log_time_ns
            elif message.event in ("stopped", "aborted"):
                started = self._open.pop((cell, message.skill, message.repetition), None)
                if started is not None:
                    self._ended.append((cell, message.skill, message.repetition, started))
                    self.stops[(cell, started)] = (message.stamp_ns, recorded.log_time_ns)
        elif (
            isinstance(message, ServiceStatus)
            and recorded.channel.kind == "reply"
            and message.service == keys.Service.FUSION
            and recorded.topic == keys.STATUS.key(cell, service=keys.Service.FUSION)
        ):
            waiting = []
            for ended in self._ended:
                if ended[0] == cell and listed_decisions(message.details, ended[1], ended[2]) is not None:
                    self.statuses[(cell, ended[3])] = (recorded, message)
                else:
                    waiting.append(ended)
            self._ended = waiting

    def status(self, cell: str, started_log_ns: int) -> tuple[RecordedMessage, ServiceStatus] | None:
        """The recorded fusion status listing the late arrivals of the repetition started at ``started_log_ns``."""
        return self.statuses.get((cell, started_log_ns))

    def decisions(self, cell: str, started_log_ns: int, skill: str, repetition: int) -> RecordedDecisions | None:
        """That repetition's recorded decisions (None: no recorded status lists them)."""
        found = self.status(cell, started_log_ns)
        return None if found is None else listed_decisions(found[1].details, skill, repetition)


@dataclass
class _Repetition:
    number: int
    start_ns: int
    start_log_ns: int
    stop_ns: int | None = None
    stop_log_ns: int | None = None
    outcome: str = "no stop"
    reason: str = ""


def fuse(
    recording: str | Path | McapFile,
    store_dir: str | Path,
    settings: FusionSettings | None = None,
    cell: str | None = None,
    overwrite: bool = False,
) -> FuseResult:
    """Re-run fusion and training on ``recording`` into the model store ``store_dir`` (see the module doc)."""
    file = recording if isinstance(recording, McapFile) else McapFile(recording)
    cell = cell or recording_cell(file)
    if cell is None:
        raise FuseError(f"{file.name}: cannot tell the recording's cell; pass --cell")
    source = "--settings"
    if settings is None:
        values, source = recorded_fusion_settings(file, cell)
        if values is None:
            raise FuseError(
                f"{file.name} holds no fusion settings (no laif.service.fusion metadata and no "
                "fusion status reply): pass --settings fusion.toml"
            )
        try:
            settings = _RecordedFusionSettings(**migrated_fusion_settings(values))
        except Exception as exc:  # noqa: BLE001 - pydantic's error, with the recorded value
            raise FuseError(f"the recorded fusion settings do not load in this version: {exc}") from None
    skill = settings.skill
    result = FuseResult(str(store_dir), cell, skill, source)
    result.warnings += [f"recording: {p}" for p in file.problems]

    state_key = keys.ROBOT_STATE.key(cell)
    event_key = keys.REPETITION_EVENT.key(cell)
    fingertips = keys.FINGERTIP.pattern(cell)
    status_key = keys.STATUS.key(cell, service=keys.Service.FUSION)
    models_key = keys.MODEL.pattern(cell)
    cameras = {c.name: c for c in settings.cameras}
    poses = PoseHistory(capacity=1 << 40)
    state_stamps: list[int] = []
    observations: list[tuple[int, FingertipObservation]] = []
    repetitions: list[_Repetition] = []
    open_reps: dict[int, _Repetition] = {}
    decisions = RecordedLateArrivals()
    models: list[tuple[int, ModelRecord]] = []
    for recorded, message in file.decoded([state_key, event_key, fingertips, status_key, models_key]):
        topic = recorded.topic
        decisions.feed(recorded, message)
        if topic == state_key and isinstance(message, RobotState):
            poses.add(message.stamp_ns, np.array(message.camera_position_m), np.array(message.camera_quat_wxyz))
            state_stamps.append(message.stamp_ns)
        elif isinstance(message, FingertipObservation):
            if message.camera in cameras:
                observations.append((recorded.log_time_ns, message))
        elif isinstance(message, RepetitionEvent):
            if message.skill != skill:
                continue
            if message.event == "started":
                rep = open_reps[message.repetition] = _Repetition(
                    message.repetition, message.stamp_ns, recorded.log_time_ns
                )
                repetitions.append(rep)
            elif message.event in ("stopped", "aborted") and message.repetition in open_reps:
                rep = open_reps.pop(message.repetition)
                rep.stop_ns, rep.stop_log_ns = message.stamp_ns, recorded.log_time_ns
                rep.outcome, rep.reason = message.event, message.reason
        elif isinstance(message, ModelRecord) and message.skill == skill:
            models.append((recorded.log_time_ns, message))
    if not repetitions:
        result.warnings.append(f"no repetition of skill {skill!r} started in the recording: nothing to re-fuse")

    store = ModelStore(store_dir)
    existing = store.repetitions(skill)
    started = {rep.number for rep in repetitions}
    if existing and not overwrite:
        raise FuseError(
            f"the store {store_dir} already holds repetitions {existing} of {skill!r}: "
            "use an empty directory (or --overwrite)"
        )
    for _log, record in sorted(models, key=lambda item: item[1].repetition):
        if record.repetition not in started and record.repetition not in store.repetitions(skill):
            store.save(record, overwrite=overwrite)
            result.seeded.append(record.repetition)

    pose_at = camera_pose_lookup(settings.cameras, poses)
    stamps = np.array(state_stamps, dtype=np.int64)
    for rep in repetitions:
        began = time.perf_counter()
        outcome = FusedRepetition(rep.number, rep.start_ns, rep.stop_ns or 0, rep.outcome, rep.reason)
        result.repetitions.append(outcome)
        if rep.stop_ns is None or rep.stop_log_ns is None:
            result.warnings.append(f"repetition {rep.number} has no stop event in the recording: not re-fused")
            continue
        if rep.outcome == "aborted":
            continue
        listed = decisions.decisions(cell, rep.start_log_ns, skill, rep.number)
        decided = listed or NOTHING_RECORDED
        outcome.late_arrivals_recorded = listed is not None
        if listed is None:
            result.warnings.append(
                f"repetition {rep.number}: the fusion status after it is not in the recording; "
                "assuming no observation arrived late"
            )
        if any(c.mount == "robot" for c in cameras.values()):
            _check_states(stamps, rep, settings, result)
        first_log_ns = observations[0][0] if observations else None
        if first_log_ns is not None and first_log_ns > rep.start_ns - settings.max_observation_age_s * 1e9:
            result.warnings.append(
                f"repetition {rep.number}: the recording's first observation was received "
                f"{(first_log_ns - rep.start_ns) / 1e6:+.0f} ms from its start; the live fusion may have used "
                f"observations up to {settings.max_observation_age_s:g} s (max_observation_age_s) before it that "
                "the recording lacks (start recording earlier)"
            )
        latest = store.latest(skill)
        if rep.number > 1 and (latest is None or latest.repetition != rep.number - 1):
            result.warnings.append(
                f"repetition {rep.number}: the model of repetition {rep.number - 1} is not in "
                "the recording or the store; its prior differs from the live run's"
            )
        fusion = RepetitionFusion(rep.start_ns, prior_for(latest, settings.model), settings, pose_at)
        earliest = rep.start_ns - int(round(settings.max_observation_age_s * 1e9)) - 1
        for log_ns, observation in observations:
            if not earliest <= observation.stamp_ns <= rep.stop_ns:
                continue
            # One the live repetition never received (it arrived after the end) is left out.
            first_tick = decided.first_tick(observation, after_stop=log_ns > rep.stop_log_ns)
            if first_tick is None:
                continue
            if fusion.add(observation, first_tick=first_tick):
                outcome.observations += 1
        outcome.late_arrivals = len(decided.late)
        fusion.advance(rep.stop_ns)
        outcome.ticks = fusion.ticks
        if fusion.ticks < 2:
            outcome.outcome, outcome.reason = "too short", f"{rep.reason}: too short to learn"
            continue
        record = fusion.training_record(
            skill,
            rep.number,
            rep.stop_ns,
            settings.dmp,
            store.history(skill, rep.number) if settings.model.estimates_spread else [],
        )
        outcome.path = str(store.save(record, overwrite=overwrite))
        outcome.outcome = "trained"
        outcome.measured_ticks = record.stats.measured_ticks
        outcome.mean_det_P = record.stats.mean_det_P
        live = next((m for log, m in models if m.repetition == rep.number and log >= rep.stop_log_ns), None)
        if live is not None:
            outcome.identical_to_live = live.encode() == record.encode()
            outcome.max_abs_diff_weights = _max_diff(live.dmp.get("weights"), record.dmp.get("weights"))
            outcome.max_abs_diff_P = _max_diff(live.covariances_m2, record.covariances_m2)
            outcome.differing_fields = _differing_fields(live, record)
        outcome.seconds = time.perf_counter() - began
    return result


def _differing_fields(live: ModelRecord, fused: ModelRecord) -> list[str]:
    """The names of the fields in which two records differ (the DMP's by key)."""
    one, other = live.model_dump(mode="json"), fused.model_dump(mode="json")
    names = [name for name in one if name != "dmp" and one[name] != other.get(name)]
    dmp, fused_dmp = one.get("dmp") or {}, other.get("dmp") or {}
    names += [f"dmp.{key}" for key in sorted(set(dmp) | set(fused_dmp)) if dmp.get(key) != fused_dmp.get(key)]
    return names


def _check_states(stamps: np.ndarray, rep: _Repetition, settings: FusionSettings, result: FuseResult) -> None:
    assert rep.stop_ns is not None
    inside = stamps[(stamps >= rep.start_ns - int(settings.max_observation_age_s * 1e9)) & (stamps <= rep.stop_ns)]
    if inside.size < 2:
        result.warnings.append(f"repetition {rep.number}: no robot states recorded during it")
        return
    gap = float(np.diff(inside).max()) / 1e9
    if settings.pose_wait_s > 0 and gap > settings.pose_wait_s:
        result.warnings.append(
            f"repetition {rep.number}: the robot states have a {gap:.3f} s gap (more than "
            f"pose_wait_s = {settings.pose_wait_s} s): the live run may have fused without "
            "them, the offline poses can differ"
        )


def _max_diff(a: Any, b: Any) -> float | None:
    try:
        return float(np.max(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))))
    except (TypeError, ValueError):
        return None


# -- command line --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="the recording (MCAP)")
    parser.add_argument(
        "--settings",
        type=Path,
        default=None,
        metavar="FUSION_TOML",
        help="fusion settings to use instead of the recorded ones (LAIF_FUSION__* apply on top)",
    )
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        metavar="STORE_DIR",
        help="model store to write (default: <FILE without .mcap>.fused next to the file)",
    )
    parser.add_argument("--cell", default=None, help="the recording's cell (default: from its metadata)")
    parser.add_argument("--overwrite", action="store_true", help="replace repetitions already in the store")
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit with 1 unless at least one repetition was re-fused and every re-fused model is "
        "identical to the recorded live one",
    )
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def main(args: argparse.Namespace) -> int:
    settings = None
    if args.settings is not None:
        try:
            settings = load_settings(FusionSettings, "fusion", args.settings)
        except SettingsError as exc:
            raise FuseError(str(exc)) from None
    output = args.output or args.file.with_suffix(".fused")
    with McapFile(args.file) as file:
        result = fuse(file, output, settings, args.cell, args.overwrite)
    if args.json:
        print(json.dumps(result.as_dict(), indent=2))
    else:
        print(f"{args.file}: cell {result.cell}, skill {result.skill}, settings {result.settings_source}")
        if result.seeded:
            print(f"  seeded the store with the recorded models of repetitions {result.seeded}")
        for rep in result.repetitions:
            same = {
                True: "identical to the live model",
                False: "DIFFERS from the live model",
                None: "(live model not recorded)",
            }[rep.identical_to_live]
            detail = (
                ""
                if rep.identical_to_live is not False
                else f" (max |dW| {rep.max_abs_diff_weights:.3g}, max |dP| {rep.max_abs_diff_P:.3g}; differing: "
                f"{', '.join(rep.differing_fields)})"
            )
            if rep.outcome == "trained":
                print(
                    f"  repetition {rep.repetition}: {rep.ticks} ticks ({rep.measured_ticks} measured), "
                    f"{rep.observations} observations, {rep.late_arrivals} late arrivals, mean det P "
                    f"{rep.mean_det_P:.3g}: {same}{detail}"
                )
            else:
                print(f"  repetition {rep.repetition}: {rep.outcome} ({rep.reason})")
        for warning in result.warnings:
            print(f"  warning: {warning}")
        print(f"model store: {output}")
    if args.check:
        failures = check_failures(result)
        for failure in failures:
            print(f"laif fuse: check failed: {failure}", file=sys.stderr)
        if failures:
            return 1
    return 0


def check_failures(result: FuseResult) -> list[str]:
    """Why ``--check`` fails: nothing re-fused, or a re-fused model that is not (known to be) the live one."""
    trained = [r for r in result.repetitions if r.outcome == "trained"]
    if not trained:
        if not result.repetitions:
            return [f"nothing was re-fused: no repetition of skill {result.skill!r} started in the recording"]
        outcomes = ", ".join(f"{r.repetition}: {r.outcome}" for r in result.repetitions)
        return [f"nothing was re-fused: no recorded repetition of skill {result.skill!r} could be trained ({outcomes})"]
    failures = []
    for rep in trained:
        if rep.identical_to_live is None:
            failures.append(
                f"repetition {rep.repetition}: the live model is not in the recording, nothing to compare with"
            )
        elif not rep.identical_to_live:
            failures.append(f"repetition {rep.repetition}: the re-fused model differs from the live one")
    return failures
