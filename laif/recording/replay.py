"""``laif replay FILE.mcap``: republish a recording on Zenoh with its recorded timing (or faster).

Every message of the selected ``publish`` channels (query replies are never
republished) is put on its channel's key, payload bytes as recorded, in log
time order (for a LAIF recording: the recorder's receive order, the file's
order). Message *i* goes out at ``t0 + (log_i - log_0) / speed``
(monotonic clock; ``time.sleep`` until 0.4 ms before, then a short spin, for
sub-millisecond accuracy); ``speed = 0`` publishes as fast as the network
takes it. Stamps (``stamp_ns``) stay the recorded ones, so a fusion service
in replay mode (``follow_events = true``, which runs on the robot-state
clock) re-fuses the session; ``restamp`` shifts every stamp to the replay's
wall clock instead, for consumers that need live-looking stamps (e.g.
``--loop`` into live services). The recorded camera twist commands are left
out unless ``commands`` is set: a running robot bridge would execute them.

For that following fusion service, so that it trains the live models bit for
bit however fast the replay (as ``laif fuse`` does offline), two things
differ from the plain log-time order (not with ``restamp``, whose stamps are
no longer the recorded ones, nor with ``fusion_decisions = False``):

- one recorded reply goes out: just before each repetition's ``started``
  event, the recorded fusion status that lists the repetition's late arrivals
  (the first one after its stop, as ``laif fuse`` pairs them:
  :class:`~laif.recording.fuse.RecordedLateArrivals`) is put on the fusion's
  status key; the follower applies the live run's decisions instead of
  deciding anew from the replay's timing;
- robot states stamped past a repetition's recorded stop wait until its
  ``stopped`` (or ``aborted``) event has gone out: the live service published
  that event once its tick grid had reached the stop, on a loaded host seconds
  of robot states later, and the follower, whose grid runs on the robot-state
  clock, would fuse past a stop it does not know yet.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from laif.common import keys
from laif.common.bus import JSON_ENCODING, open_session
from laif.common.errors import InvalidMessage
from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile, RecordedMessage
from laif.deployment import connection

if TYPE_CHECKING:
    from laif.recording.fuse import RecordedLateArrivals

LOGGER = logging.getLogger("laif.replay")
COMMAND_TOPICS = (keys.TWIST,)  # published commands: a live robot bridge would execute them
_SPIN_S = 0.0004  # the last part of each wait is spun: time.sleep overshoots by ~0.1 ms


@dataclass
class ReplayStats:
    """What a replay did; ``lateness_ms_*`` are how late messages went out against their schedule."""

    published: int = 0
    loops: int = 0
    duration_s: float = 0.0
    recorded_duration_s: float = 0.0
    lateness_ms: list[float] = field(default_factory=list)
    per_topic: dict[str, int] = field(default_factory=dict)
    skipped_commands: int = 0
    fusion_decisions: int = 0  # recorded fusion statuses put before their repetitions' starts (see the module doc)

    def summary(self) -> dict[str, Any]:
        late = np.abs(np.array(self.lateness_ms)) if self.lateness_ms else np.zeros(1)
        return {
            "published": self.published,
            "loops": self.loops,
            "duration_s": self.duration_s,
            "recorded_duration_s": self.recorded_duration_s,
            "lateness_ms_p50": float(np.percentile(late, 50)),
            "lateness_ms_p99": float(np.percentile(late, 99)),
            "lateness_ms_max": float(late.max()),
            "per_topic": dict(self.per_topic),
            "skipped_commands": self.skipped_commands,
        }


class Replayer:
    """Republishes a recording (see the module doc).

    Parameters
    ----------
    session : open Zenoh session (the caller's).
    recording : path, bytes or an opened :class:`McapFile`.
    speed : 1 = recorded timing, 2 = twice as fast, 0 = as fast as possible.
    loop : start over at the end until stopped.
    key_exprs : Zenoh key expressions of the channels to replay (default: all published channels).
    start_s, end_s : replay only ``[start, end)`` seconds after the first message (log time).
    restamp : shift each message's stamps to the replay's wall clock.
    commands : also replay command streams (camera twists, which move a live robot); off by default.
    fusion_decisions : put the recorded fusion status listing each repetition's late arrivals before its
        ``started`` event (see the module doc); on by default, never with ``restamp``.
    """

    def __init__(
        self,
        session: zenoh.Session,
        recording: str | Path | bytes | McapFile,
        speed: float = 1.0,
        loop: bool = False,
        key_exprs: Iterable[str] | None = None,
        start_s: float | None = None,
        end_s: float | None = None,
        restamp: bool = False,
        commands: bool = False,
        fusion_decisions: bool = True,
    ) -> None:
        if speed < 0:
            raise RecordingError(f"speed {speed}: must be >= 0 (0: as fast as possible)")
        self.session = session
        self.file = recording if isinstance(recording, McapFile) else McapFile(recording)
        self.speed = speed
        self.loop = loop
        self.key_exprs = None if key_exprs is None else list(key_exprs)
        self.start_s, self.end_s = start_s, end_s
        self.restamp = restamp
        self.commands = commands
        self.fusion_decisions = fusion_decisions and not restamp
        self._decisions: RecordedLateArrivals | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.stats = ReplayStats()

    def _window(self) -> tuple[int | None, int | None]:
        if self.start_s is None and self.end_s is None:
            return None, None
        first = next(iter(self.file.messages(kinds=("publish",))), None)
        if first is None:
            return None, None
        origin = first.log_time_ns
        return (
            None if self.start_s is None else origin + int(self.start_s * 1e9),
            None if self.end_s is None else origin + int(self.end_s * 1e9),
        )

    def _publisher(self, key: str) -> zenoh.Publisher:
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = self.session.declare_publisher(
                key, encoding=JSON_ENCODING, congestion_control=zenoh.CongestionControl.BLOCK
            )
        return publisher

    def run(self, stop: threading.Event | None = None) -> ReplayStats:
        """Replay until the end (or forever with ``loop``) or until ``stop`` is set; returns the statistics."""
        stop = stop or threading.Event()
        start_ns, end_ns = self._window()
        began = time.monotonic()
        try:
            while not stop.is_set():
                count = self._one_pass(stop, start_ns, end_ns)
                self.stats.loops += 1
                if not self.loop or count == 0:
                    break
        finally:
            for publisher in self._publishers.values():
                try:
                    publisher.undeclare()
                except zenoh.ZError:
                    pass
            self._publishers.clear()
            self.stats.duration_s = time.monotonic() - began
        if self.file.problems:
            LOGGER.warning("the recording is damaged; replayed what could be read: %s", "; ".join(self.file.problems))
        return self.stats

    def _one_pass(self, stop: threading.Event, start_ns: int | None, end_ns: int | None) -> int:
        origin_log: int | None = None
        origin_wall = 0.0
        shift_ns = 0
        count = 0
        speed = self.speed
        lateness = self.stats.lateness_ms
        if self.fusion_decisions and self._decisions is None:
            from laif.recording.fuse import RecordedLateArrivals  # fusion's code: only when needed

            self._decisions = RecordedLateArrivals.read(self.file)
        order = None if self._decisions is None else _FollowOrder(self._decisions)
        for message in _in_log_time_order(self.file.messages(self.key_exprs, start_ns, end_ns, kinds=("publish",))):
            if stop.is_set():
                break
            if not self.commands and _is_command(message.topic):
                self.stats.skipped_commands += 1
                continue
            if origin_log is None:
                origin_log, origin_wall = message.log_time_ns, time.monotonic()
                shift_ns = time.time_ns() - message.log_time_ns
            if order is not None and order.hold(message):
                continue  # goes out after the repetition's stop event
            if speed > 0:
                target = origin_wall + (message.log_time_ns - origin_log) / 1e9 / speed
                # time.sleep, not Event.wait: a timed wait on a lock wakes up to milliseconds late.
                while (wait := target - time.monotonic()) > _SPIN_S and not stop.is_set():
                    time.sleep(min(wait - _SPIN_S, 0.05))
                if stop.is_set():
                    break
                while time.monotonic() < target:
                    time.sleep(0)  # spin, but let other threads (and their GIL needs) run
                lateness.append((time.monotonic() - target) * 1e3)
            status = None if order is None else order.before(message)
            if status is not None:
                self._publisher(status.topic).put(status.data)
                self.stats.fusion_decisions += 1
            count += self._put(message, shift_ns)
            for held in [] if order is None else order.after(message):
                count += self._put(held, shift_ns)
        for held in [] if order is None else order.flush():
            count += self._put(held, shift_ns)
        if origin_log is not None:
            self.stats.recorded_duration_s = max(
                self.stats.recorded_duration_s, (message.log_time_ns - origin_log) / 1e9
            )
        return count

    def _put(self, message: RecordedMessage, shift_ns: int) -> int:
        data = _restamped(message, shift_ns) if self.restamp else message.data
        self._publisher(message.topic).put(data)
        self.stats.per_topic[message.topic] = self.stats.per_topic.get(message.topic, 0) + 1
        self.stats.published += 1
        return 1


class _FollowOrder:
    """What a following fusion needs besides the log-time order (see the module doc), from the recording's
    repetitions (:class:`~laif.recording.fuse.RecordedLateArrivals`)."""

    def __init__(self, decisions: RecordedLateArrivals) -> None:
        self.decisions = decisions
        self.channels: dict[int, tuple[str, keys.Topic | None]] = {}  # channel id -> (cell, topic)
        self.stopping: dict[str, tuple[int, int]] = {}  # cell -> the replayed repetition's (stop stamp, event log)
        self.held: dict[str, list[RecordedMessage]] = {}

    def _channel(self, message: RecordedMessage) -> tuple[str, keys.Topic | None]:
        known = self.channels.get(message.channel.id)
        if known is None:
            topic = message.topic
            known = self.channels[message.channel.id] = (keys.cell_of(topic), keys.topic_for_key(topic))
        return known

    def hold(self, message: RecordedMessage) -> bool:
        """Whether ``message`` is a robot state past the replayed repetition's stop (then kept for :meth:`after`)."""
        cell, topic = self._channel(message)
        stopping = self.stopping.get(cell)
        if topic is not keys.ROBOT_STATE or stopping is None or message.publish_time_ns <= stopping[0]:
            return False
        self.held.setdefault(cell, []).append(message)
        return True

    def before(self, message: RecordedMessage) -> RecordedMessage | None:
        """The recorded fusion status to put just before ``message`` (a ``started`` event), if any."""
        cell, topic = self._channel(message)
        if topic is not keys.REPETITION_EVENT:
            return None
        stop = self.decisions.stops.get((cell, message.log_time_ns))
        if stop is not None:
            self.stopping[cell] = stop
        paired = self.decisions.status(cell, message.log_time_ns)
        return None if paired is None else paired[0]

    def after(self, message: RecordedMessage) -> list[RecordedMessage]:
        """The robot states held back until ``message`` (the replayed repetition's stop event) had gone out."""
        cell, topic = self._channel(message)
        stopping = self.stopping.get(cell)
        if topic is not keys.REPETITION_EVENT or stopping is None or message.log_time_ns != stopping[1]:
            return []
        del self.stopping[cell]
        return self.held.pop(cell, [])

    def flush(self) -> list[RecordedMessage]:
        """Whatever is still held at the end of the pass (a stop event outside the replayed window)."""
        held = [m for messages in self.held.values() for m in messages]
        self.held.clear()
        self.stopping.clear()
        return held


def _is_command(topic: str) -> bool:
    """Whether ``topic`` carries commands to the robot (not replayed unless asked: they would move it)."""
    return keys.topic_for_key(topic) in COMMAND_TOPICS


def _in_log_time_order(
    messages: Iterable[RecordedMessage], window_ns: int = 2_000_000_000
) -> Iterator[RecordedMessage]:
    """``messages`` sorted by log time, file order among equal times, through a ``window_ns`` reorder buffer.

    A LAIF recording is written in receive order, so this is its file order;
    files from other writers may hold messages out of log-time order by up to
    the window.
    """
    heap: list[tuple[int, int, RecordedMessage]] = []
    newest = None
    for index, message in enumerate(messages):
        heapq.heappush(heap, (message.log_time_ns, index, message))
        newest = message.log_time_ns if newest is None else max(newest, message.log_time_ns)
        while heap and heap[0][0] < newest - window_ns:
            yield heapq.heappop(heap)[2]
    while heap:
        yield heapq.heappop(heap)[2]


def _restamped(message: RecordedMessage, shift_ns: int) -> bytes:
    """The payload with ``stamp_ns`` (and the Foxglove ``timestamp``, ``source_stamp_ns``) shifted."""
    try:
        document = json.loads(message.data)
    except ValueError:
        return message.data
    if not isinstance(document, dict):
        return message.data
    for name in ("stamp_ns", "source_stamp_ns"):
        if isinstance(document.get(name), int) and document[name] > 0:
            document[name] += shift_ns
    timestamp = document.get("timestamp")
    if isinstance(timestamp, dict) and isinstance(document.get("stamp_ns"), int):
        sec, nsec = divmod(document["stamp_ns"], 1_000_000_000)
        document["timestamp"] = {"sec": sec, "nsec": nsec}
    model = message.channel.model
    if model is not None:
        try:
            return model.model_validate(document).encode()
        except Exception:  # noqa: BLE001 - keep the recorded bytes rather than publish something invalid
            return message.data
    return json.dumps(document, separators=(",", ":")).encode()


# -- command line --------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="the recording (MCAP)")
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="1 = recorded timing (default), 2 = twice as fast, 0 = as fast as possible",
    )
    parser.add_argument("--loop", action="store_true", help="start over at the end (Ctrl-C stops)")
    parser.add_argument(
        "--keys",
        nargs="+",
        metavar="KEYEXPR",
        help="replay only the channels matching these key expressions (default: all published)",
    )
    parser.add_argument(
        "--start",
        type=float,
        default=None,
        metavar="S",
        help="start this many seconds after the recording's first message",
    )
    parser.add_argument(
        "--end", type=float, default=None, metavar="S", help="end this many seconds after the recording's first message"
    )
    parser.add_argument(
        "--restamp",
        action="store_true",
        help="shift every stamp_ns to the replay's wall clock (default: recorded stamps)",
    )
    parser.add_argument(
        "--commands",
        action="store_true",
        help="also replay the recorded camera twist commands (a running robot bridge follows them)",
    )
    connection.add_arguments(parser)  # --cell: replay only laif/<cell>/** (default: every recorded channel)
    parser.add_argument("--json", action="store_true", help="print the replay statistics as JSON")


def main(args: argparse.Namespace) -> int:
    from laif.common.service import install_stop_signals

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    recording = McapFile(args.file)
    stop = threading.Event()
    restore = install_stop_signals(stop)
    joined = connection.resolve(args)
    selected = args.keys if args.keys or args.cell is None else [keys.PREFIX.format(cell=args.cell) + "/**"]
    try:
        with open_session(joined.zenoh) as session:
            replayer = Replayer(
                session, recording, args.speed, args.loop, selected, args.start, args.end, args.restamp, args.commands
            )
            stats = replayer.run(stop)
    except InvalidMessage as exc:
        raise RecordingError(str(exc)) from None
    finally:
        restore()
        recording.close()
    summary = stats.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"replayed {summary['published']} messages in {summary['duration_s']:.2f} s "
            f"(recorded {summary['recorded_duration_s']:.2f} s, {summary['loops']} pass(es)); "
            f"lateness p50 {summary['lateness_ms_p50']:.3f} ms, p99 {summary['lateness_ms_p99']:.3f} ms"
        )
    return 0
