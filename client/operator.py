"""The operator's client of a cell: move the robot, run repetitions, wait for their events, read statuses.

Everything that commands the services goes through :class:`OperatorClient`:
the demo, the pipeline and fault benchmarks, a lab's operator console. A
command is a query answered by a :class:`~laif.common.messages.CommandReply`;
a refused command, an error reply or no reply raises :class:`OperatorError`
naming the service, the key and the reason, so a caller never parses a
reply's text.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, TypeVar

import zenoh

from laif.common import keys
from laif.common.bus import Bus, QueryFailed
from laif.common.errors import LaifError
from laif.common.messages import (
    CommandReply,
    Message,
    ModelRecord,
    RepetitionCommand,
    RepetitionEvent,
    RobotCommand,
    RobotState,
    ServiceStatus,
)

#: The services the client commands, as their status and liveliness keys name them.
ROBOT_BRIDGE = "robot-bridge"
FUSION = "fusion"
#: The robot is at rest when every joint is slower than this, rad/s,
AT_REST_RAD_S = 1e-3
#: and at a commanded configuration when every joint is this close to it, rad.
AT_TARGET_RAD = 1e-3
#: Without a target to compare with, a state received this long after the accepted move shows the move, s.
MOVE_VISIBLE_AFTER_S = 0.1
#: How often a wait for a repetition's end checks the operator's stop request, s.
STOP_POLL_S = 0.05

R = TypeVar("R", bound=Message)
EventName = Literal["started", "stopped", "aborted", "trained", "store_failed"]


class OperatorError(LaifError):
    """A command refused or unanswered, or an awaited event that did not come: names service, key and reason."""

    def __init__(self, service: str, key: str, reason: str) -> None:
        self.service = service
        self.key = key
        self.reason = reason
        super().__init__(f"{service} ({key}): {reason}")


@dataclass(frozen=True)
class RepetitionReply:
    """Fusion's answer to an accepted start, stop or abort: the repetition it applies to."""

    repetition: int
    message: str
    stamp_ns: int


class OperatorClient:
    """Commands and observations of one cell's services for one skill, on the caller's bus.

    ``skill`` is the one fusion learns (its setting ``skill``); ``command_timeout_s`` bounds every command.

    From construction on it keeps the repetition events and the newest robot
    state, so that an event published right after a command is never missed.
    """

    def __init__(self, bus: Bus, skill: str = "default", command_timeout_s: float = 10.0) -> None:
        self.bus = bus
        self.cell = bus.cell
        self.skill = skill
        self.command_timeout_s = command_timeout_s
        self._lock = threading.Lock()
        self._event_arrived = threading.Condition(self._lock)
        self._events: list[RepetitionEvent] = []
        # Where the events of the latest start of a repetition begin: after a fusion crash the interrupted
        # repetition's number is started again, and its old events must not answer for the new one.
        self._first_event_of: dict[int, int] = {}
        self._state: RobotState | None = None
        self._state_arrived_s = 0.0
        bus.subscribe(keys.ROBOT_STATE.key(self.cell), RobotState, self._on_state)
        bus.subscribe(keys.REPETITION_EVENT.key(self.cell), RepetitionEvent, self._on_event)

    # -- observations (Zenoh's threads) ----------------------------------------------------------------

    def _on_state(self, state: RobotState) -> None:
        with self._lock:
            self._state = state
            self._state_arrived_s = time.monotonic()

    def _on_event(self, event: RepetitionEvent) -> None:
        with self._lock:
            self._events.append(event)
            self._event_arrived.notify_all()

    def latest_state(self) -> RobotState | None:
        """The newest robot state received, or ``None`` before the first."""
        with self._lock:
            return self._state

    # -- the robot -----------------------------------------------------------------------------------

    def move_to(
        self, joints: Sequence[float] | None = None, timeout_s: float = 60.0, speed_scale: float = 1.0
    ) -> CommandReply:
        """Move the robot to ``joints`` (6, rad), or without them to the bridge's start configuration
        (its setting ``start_joint_positions_rad``), and wait until it is there and at rest."""
        target = None if joints is None else tuple(float(q) for q in joints)
        reply = self._command(
            ROBOT_BRIDGE,
            keys.ROBOT_COMMAND.key(self.cell),
            RobotCommand.from_fields(
                stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=target, speed_scale=speed_scale
            ),
        )
        accepted_s = time.monotonic()
        deadline = accepted_s + timeout_s
        while time.monotonic() < deadline:
            if self._arrived(target, accepted_s):
                return reply
            time.sleep(0.02)
        where = "its start configuration" if target is None else f"{target}"
        raise OperatorError(
            ROBOT_BRIDGE,
            keys.ROBOT_STATE.key(self.cell),
            f"the robot did not reach {where} at rest within {timeout_s:.0f} s",
        )

    def _arrived(self, target: tuple[float, ...] | None, accepted_s: float) -> bool:
        """Whether the newest state shows the robot at rest at ``target`` (without one: after the move began)."""
        with self._lock:
            state, arrived_s = self._state, self._state_arrived_s
        if state is None or state.mode == "moving" or max(map(abs, state.joint_velocities_rad_s)) >= AT_REST_RAD_S:
            return False
        if target is None:
            return arrived_s - accepted_s >= MOVE_VISIBLE_AFTER_S
        return max(abs(q - t) for q, t in zip(state.joint_positions_rad, target, strict=True)) < AT_TARGET_RAD

    def stop_robot(self) -> CommandReply:
        """Stop the robot: it ramps to rest and refuses twists and moves until :meth:`resume`."""
        return self._robot_command("stop")

    def resume(self) -> CommandReply:
        """Let the robot follow twists and moves again after a stop."""
        return self._robot_command("resume")

    def _robot_command(self, action: Literal["stop", "resume"]) -> CommandReply:
        return self._command(
            ROBOT_BRIDGE, keys.ROBOT_COMMAND.key(self.cell), RobotCommand(stamp_ns=time.time_ns(), action=action)
        )

    # -- repetitions ---------------------------------------------------------------------------------

    def start_repetition(self) -> RepetitionReply:
        """Start a repetition of the skill; the reply names its number."""
        with self._lock:
            first_event = len(self._events)
        reply = self._repetition_command("start")
        with self._lock:
            self._first_event_of[reply.repetition] = first_event
        return reply

    def stop_repetition(self) -> RepetitionReply:
        """End the running repetition: fusion trains and stores its model."""
        return self._repetition_command("stop")

    def abort_repetition(self) -> RepetitionReply:
        """End the running repetition without training a model."""
        return self._repetition_command("abort")

    def _repetition_command(self, action: Literal["start", "stop", "abort"]) -> RepetitionReply:
        key = keys.REPETITION_COMMAND.key(self.cell)
        reply = self._command(FUSION, key, RepetitionCommand(stamp_ns=time.time_ns(), action=action, skill=self.skill))
        if reply.repetition is None:
            raise OperatorError(FUSION, key, f"the accepted {action} names no repetition: {reply.message!r}")
        return RepetitionReply(reply.repetition, reply.message, reply.stamp_ns)

    def wait_for_event(
        self, repetition: int, event: EventName | tuple[EventName, ...], timeout_s: float
    ) -> RepetitionEvent:
        """The first ``event`` (or one of several) of ``repetition`` since this client last started it.

        An ``aborted`` event that is not among those awaited raises :class:`OperatorError` with its reason, and
        so does the timeout.
        """
        awaited = (event,) if isinstance(event, str) else event
        found = self._wait_for(repetition, awaited, timeout_s)
        if found is None:
            names = " or ".join(f"'{name}'" for name in awaited)
            raise OperatorError(
                FUSION,
                keys.REPETITION_EVENT.key(self.cell),
                f"no {names} event for repetition {repetition} within {timeout_s:.0f} s",
            )
        return found

    def stop_after(
        self,
        repetition: int,
        wait_s: float | None,
        timeout_s: float = 10.0,
        stop_requested: threading.Event | None = None,
    ) -> RepetitionEvent:
        """Let the data end ``repetition`` (fusion's end detection) for up to ``wait_s`` (None: as long as it
        takes), else stop it then; ``stop_requested`` (the operator's Enter) stops it at once.

        Returns its ``stopped`` event (whose reason says which); an ``aborted`` one raises
        :class:`OperatorError`.
        """
        deadline = None if wait_s is None else time.monotonic() + wait_s
        while deadline is None or time.monotonic() < deadline:
            if stop_requested is not None and stop_requested.is_set():
                break
            chunk = STOP_POLL_S if deadline is None else min(STOP_POLL_S, max(0.0, deadline - time.monotonic()))
            stopped = self._wait_for(repetition, ("stopped",), chunk)
            if stopped is not None:
                return stopped
        try:
            self.stop_repetition()
        except OperatorError:
            pass  # the data ended it in the meantime: its event tells
        return self.wait_for_event(repetition, "stopped", timeout_s)

    def _wait_for(self, repetition: int, awaited: tuple[EventName, ...], timeout_s: float) -> RepetitionEvent | None:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while True:
                for candidate in self._events[self._first_event_of.get(repetition, 0) :]:
                    if candidate.repetition != repetition:
                        continue
                    if candidate.event in awaited:
                        return candidate
                    if candidate.event == "aborted":
                        raise OperatorError(
                            FUSION,
                            keys.REPETITION_EVENT.key(self.cell),
                            f"repetition {repetition} was aborted: {candidate.reason}",
                        )
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._event_arrived.wait(remaining)

    def model(self, repetition: int, timeout_s: float | None = None) -> ModelRecord:
        """The trained model of ``repetition`` of the skill."""
        key = keys.MODEL.key(self.cell, skill=self.skill, repetition=repetition)
        return self._query(FUSION, key, ModelRecord, None, timeout_s)

    # -- statuses ------------------------------------------------------------------------------------

    def status(self, service: str, timeout_s: float = 2.0) -> ServiceStatus:
        """The status of one service (``robot-bridge``, ``fusion``, ``viewpoint``, ``perception``...)."""
        return self._query(service, keys.STATUS.key(self.cell, service=service), ServiceStatus, None, timeout_s)

    def statuses(self, timeout_s: float = 2.0) -> dict[str, ServiceStatus]:
        """The status of every service of the cell that answers, by service name."""
        key = keys.STATUS.pattern(self.cell)
        try:
            replies = self.bus.query(key, ServiceStatus, timeout_s=timeout_s)
        except QueryFailed as exc:
            raise OperatorError("every service", key, "; ".join(exc.errors)) from None
        return {status.service: status for status in replies}

    def alive(self, timeout_s: float = 1.0) -> set[str]:
        """The services whose liveliness token is up (each is ready); empty when the router is unreachable."""
        try:
            replies = self.bus.session.liveliness().get(keys.ALIVE.pattern(self.cell), timeout=timeout_s)
            return {str(reply.ok.key_expr).rsplit("/", 1)[1] for reply in replies if reply.ok is not None}
        except zenoh.ZError:
            return set()

    # -- queries -------------------------------------------------------------------------------------

    def _command(self, service: str, key: str, request: RobotCommand | RepetitionCommand) -> CommandReply:
        reply = self._query(service, key, CommandReply, request, None)
        if not reply.ok:
            raise OperatorError(service, key, f"{request.action} refused: {reply.message}")
        return reply

    def _query(
        self, service: str, key: str, reply_model: type[R], request: Message | None, timeout_s: float | None
    ) -> R:
        try:
            replies = self.bus.query(
                key, reply_model, request, timeout_s=self.command_timeout_s if timeout_s is None else timeout_s
            )
        except QueryFailed as exc:
            raise OperatorError(service, key, "; ".join(exc.errors)) from None
        if len(replies) != 1:
            raise OperatorError(service, key, f"{len(replies)} services answered; one was expected")
        return replies[0]


def alive_cells(session: zenoh.Session, timeout_s: float = 1.0) -> list[str]:
    """The cells with at least one liveliness token up on the router ``session`` reaches, sorted."""
    try:
        replies = session.liveliness().get(keys.ALIVE.pattern("*"), timeout=timeout_s)
        return sorted({str(reply.ok.key_expr).split("/")[1] for reply in replies if reply.ok is not None})
    except zenoh.ZError:
        return []
