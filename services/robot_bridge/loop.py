"""The robot loop: one fixed-period thread that owns the robot.

Per cycle: read the joints, apply queued commands, update the kinematics,
choose the joint velocity (follow the latest fresh twist through
:func:`~laif.services.robot_bridge.safety.limit_command`, ramp to rest, or
track a joint move), send it, and hand the state over for publication.

The loop never waits for Zenoh. Twists arrive in a :class:`Mailbox` that
the subscriber overwrites and the loop polls; commands arrive in a queue the
loop drains without blocking, and the caller waits for the loop's reply;
states leave through a callback that must only hand them on (the service
posts them to its publisher thread).

Safety rules the loop enforces:

- a twist older than the command timeout is not followed: the watchdog
  ramps the joints to rest at the acceleration limit;
- ``stop`` always wins: it cancels any move, ramps to rest, and twists and
  moves are refused until ``resume``;
- a safety stop of the robot (protective stop, emergency stop) issues
  ``speedStop`` and holds; when it clears the loop stays stopped until
  ``resume``;
- a lost connection issues ``speedStop`` and reconnects (then stays stopped)
  or ends the loop with :class:`RobotFault`;
- every exit, clean or not, ends with ``speedStop`` (:meth:`RobotLoop.command_rest`).

Read-only (the bridge's ``read_only`` dry run, with a read-only backend):
every cycle runs as above, on the robot's real joints, and the joint
velocity it would send goes into the published state
(:attr:`RobotSnapshot.command`) and into the next cycle's limits exactly as a
sent one would, but nothing is sent: no ``speedJ``, no ``speedStop``, no
recovery after a safety stop, and ``move_to`` is refused. The paths that end
in rest end with a would-be command of zero.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from laif.common.bus import RateLimitedLog
from laif.common.geometry import FloatArray
from laif.common.messages import CommandReply, RobotCommand
from laif.common.workspace import camera_region
from laif.services.robot_bridge.backend import ConnectionLost, JointReading, RobotBackend, RobotFault
from laif.services.robot_bridge.config import LoopSettings
from laif.services.robot_bridge.kinematics import FrameState, UR5eKinematics
from laif.services.robot_bridge.mailbox import Mailbox
from laif.services.robot_bridge.safety import (
    LIMIT_NAMES,
    SafetyLimits,
    brake_command,
    limit_command,
    limit_joint_velocity,
)
from laif.services.robot_bridge.trajectory import JointMove, plan_joint_move

Mode = Literal["idle", "running", "moving", "stopped", "fault"]

#: A cycle longer than this many periods is an overrun.
OVERRUN_FACTOR = 1.5
#: Gain of the position feedback around a joint move's reference, 1/s (time constant 0.1 s).
MOVE_POSITION_GAIN = 10.0
#: A joint move is done when every joint is this close to the target, rad.
MOVE_TOLERANCE_RAD = 5e-4
#: After its planned duration a joint move gets this long to settle before it is ended anyway, s.
MOVE_SETTLE_TIMEOUT_S = 1.0


class TimedTwist(NamedTuple):
    """A camera twist ``[v; omega]`` (6,), world frame, when it arrived (``time.monotonic()``, s) and the
    capture stamp of the observation it was computed from (wall clock, ns; 0: none)."""

    twist: FloatArray
    received_s: float
    source_stamp_ns: int = 0


class RobotSnapshot(NamedTuple):
    """What the loop hands over for publication (arrays are the loop's copies, not shared).

    ``command`` is the joint velocity the cycle commanded (in read-only mode:
    would have commanded), ``None`` when it commanded none (a joint move the
    robot executes itself, a safety stop).
    """

    stamp_ns: int
    q: FloatArray
    qdot: FloatArray
    camera_position: FloatArray
    camera_rotation: FloatArray
    mode: Mode
    safety_stop: str | None
    command: FloatArray | None = None
    read_only: bool = False


class LoopStatistics:
    """Cycle timing over a sliding window and event counts since the start.

    Written by the loop thread only; :meth:`summary` may be called from any
    thread (a sample being overwritten meanwhile only shifts a percentile).

    Parameters
    ----------
    period_s : float
        Nominal period, s.
    window : int
        Number of cycles the percentiles cover.
    """

    def __init__(self, period_s: float, window: int) -> None:
        self._period_s = period_s
        self._period_errors_us = np.zeros(window)
        self._compute_us = np.zeros(window)
        self._capture_to_applied_ms = np.zeros(window)
        self.twists_applied = 0  # twists from a new observation taken by a cycle
        self.periods = 0
        self.cycles = 0
        self.overruns = 0
        self.watchdog_trips = 0
        self.safety_stops = 0
        self.connection_losses = 0
        self.active_limits = dict.fromkeys(LIMIT_NAMES, 0)

    def record_period(self, period_s: float) -> None:
        self._period_errors_us[self.periods % self._period_errors_us.size] = abs(period_s - self._period_s) * 1e6
        self.periods += 1
        if period_s > OVERRUN_FACTOR * self._period_s:
            self.overruns += 1

    def record_twist_applied(self, capture_to_applied_ms: float) -> None:
        self._capture_to_applied_ms[self.twists_applied % self._capture_to_applied_ms.size] = capture_to_applied_ms
        self.twists_applied += 1

    def record_compute(self, compute_s: float) -> None:
        self._compute_us[self.cycles % self._compute_us.size] = compute_s * 1e6
        self.cycles += 1

    def summary(self) -> dict[str, Any]:
        """Counts, and p50/p99/max of the period error and compute time (us) over the window."""
        figures: dict[str, Any] = {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "watchdog_trips": self.watchdog_trips,
            "safety_stops": self.safety_stops,
            "connection_losses": self.connection_losses,
            "active_limits": dict(self.active_limits),
        }
        for name, samples, count in (
            ("period_error_us", self._period_errors_us, self.periods),
            ("cycle_compute_us", self._compute_us, self.cycles),
            # From the capture of the observation a twist was computed from to the first cycle that applies it
            # (wall clocks: across two hosts, their offset is in it).
            ("capture_to_applied_twist_ms", self._capture_to_applied_ms, self.twists_applied),
        ):
            recent = samples[: min(count, samples.size)].copy()
            for label, value in (("p50", 50.0), ("p99", 99.0), ("max", 100.0)):
                figures[f"{name}_{label}"] = float(np.percentile(recent, value)) if recent.size else None
        return figures


class _PendingCommand:
    """A command waiting for the loop; the caller blocks on ``done``."""

    def __init__(self, command: RobotCommand) -> None:
        self.command = command
        self.done = threading.Event()
        self.reply: CommandReply | None = None

    def resolve(self, ok: bool, message: str) -> None:
        self.reply = CommandReply(stamp_ns=time.time_ns(), ok=ok, message=message)
        self.done.set()


@dataclass
class _Move:
    """A joint move in progress; ``plan`` is made once the arm is at rest (loop-executed moves only)."""

    target: FloatArray
    speed: float
    acceleration: float
    plan: JointMove | None = None
    started_s: float = 0.0


def configure_loop_thread(settings: LoopSettings, logger: logging.Logger) -> dict[str, Any]:
    """Pin the calling thread and give it SCHED_FIFO if configured; warn and carry on if not permitted.

    On Linux both calls with pid 0 apply to the calling thread only, so
    Zenoh's and the publisher's threads keep their normal scheduling.

    Returns
    -------
    dict
        What the thread got: ``cpu_affinity`` (list of CPUs) and ``realtime_priority`` (``None``: normal).
    """
    if settings.cpu_affinity:
        try:
            os.sched_setaffinity(0, settings.cpu_affinity)
        except OSError as exc:
            logger.warning("could not pin the loop to CPUs %s: %s", settings.cpu_affinity, exc)
    if settings.realtime_priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.realtime_priority))
        except OSError as exc:
            logger.warning(
                "could not give the loop SCHED_FIFO priority %d: %s; running with normal priority",
                settings.realtime_priority,
                exc,
            )
    realtime = os.sched_getscheduler(0) == os.SCHED_FIFO
    return {
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "realtime_priority": os.sched_getparam(0).sched_priority if realtime else None,
    }


class RobotLoop:
    """The fixed-period control loop of one robot.

    Parameters
    ----------
    backend : RobotBackend
        Connected before :meth:`run`.
    kinematics : UR5eKinematics
        Used by the loop thread only.
    limits : SafetyLimits
    settings : LoopSettings
    start_joint_positions : (6,) array
        Target of a ``move_to`` without joint positions, rad.
    publish_state : callable
        Receives a :class:`RobotSnapshot` every ``settings.state_decimation``
        cycles, in the loop thread: it must return at once.
    logger : logging.Logger
    read_only : bool, optional
        A dry run (module docstring); the backend must be read-only too.
    """

    def __init__(
        self,
        backend: RobotBackend,
        kinematics: UR5eKinematics,
        limits: SafetyLimits,
        settings: LoopSettings,
        start_joint_positions: ArrayLike,
        publish_state: Callable[[RobotSnapshot], None],
        logger: logging.Logger,
        read_only: bool = False,
    ) -> None:
        backend_read_only = bool(getattr(backend, "read_only", False))
        if read_only != backend_read_only:
            # A dry run's loop on a commanding backend, or a commanding loop on a read-only one: a wiring bug.
            raise ValueError(
                f"a {'read-only' if read_only else 'commanding'} loop needs a "
                f"{'read-only' if read_only else 'commanding'} backend; the {backend.name} backend is "
                f"{'read-only' if backend_read_only else 'not read-only'}"
            )
        self.read_only = read_only
        self.backend = backend
        self._kinematics = kinematics
        self._limits = limits
        self._settings = settings
        self._dt = settings.period_s
        self._start_q = np.array(start_joint_positions, dtype=float)
        self._publish_state = publish_state
        self._logger = logger
        self._warn = RateLimitedLog(logger)
        self.twists: Mailbox[TimedTwist] = Mailbox()
        self._applied_source_ns = 0  # the newest twist's source stamp a cycle applied
        self._commands: queue.SimpleQueue[_PendingCommand] = queue.SimpleQueue()
        self._running = threading.Event()
        self._ended = threading.Event()
        self.statistics = LoopStatistics(settings.period_s, math.ceil(settings.statistics_window_s / settings.period_s))
        self.mode: Mode = "idle"
        self._move: _Move | None = None
        # The last joint velocity commanded (read-only: that would have been): the next cycle's limits start there.
        self._qdot_sent: FloatArray = np.zeros(6)
        self._last_cycle_start: float | None = None
        self._cycles_to_publish = 0
        self._scheduling: dict[str, Any] = {}

    # --- other threads -------------------------------------------------------------------------

    def post_twist(self, twist: ArrayLike, source_stamp_ns: int = 0) -> None:
        """Hand a camera twist ``[v; omega]`` (6,), world frame, computed from the observation captured at
        ``source_stamp_ns`` (0: none), to the loop (any thread, never blocks)."""
        self.twists.post(TimedTwist(np.array(twist, dtype=float), time.monotonic(), source_stamp_ns))

    def execute(self, command: RobotCommand, timeout_s: float = 1.0) -> CommandReply:
        """Queue ``command`` for the next cycle and wait (up to ``timeout_s``) for the loop's reply.

        A command that arrives while the loop is still starting waits for it within the same timeout.
        """
        deadline = time.monotonic() + timeout_s
        if self._ended.is_set() or not self._running.wait(timeout_s):
            return CommandReply(stamp_ns=time.time_ns(), ok=False, message="the robot loop is not running")
        pending = _PendingCommand(command)
        self._commands.put(pending)
        if self._ended.is_set():
            # The loop ended between the check and the put: nobody else will answer this command.
            self._refuse_pending_commands()
        if not pending.done.wait(max(0.0, deadline - time.monotonic())) or pending.reply is None:
            return CommandReply(
                stamp_ns=time.time_ns(), ok=False, message=f"the robot loop did not answer within {timeout_s} s"
            )
        return pending.reply

    def status(self) -> dict[str, Any]:
        """Mode, backend and :class:`LoopStatistics` figures for the status queryable."""
        return {
            "mode": self.mode,
            "read_only": self.read_only,
            "backend": self.backend.name,
            "period_s": self._dt,
            **self._scheduling,
            **self.statistics.summary(),
        }

    # --- the loop thread -----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Cycle until ``stop`` is set, then ramp to rest; every exit ends with :meth:`command_rest`.

        Raises
        ------
        RobotFault
            When the robot connection is lost for good (after commanding rest).
        """
        self._scheduling = configure_loop_thread(self._settings, self._logger)
        self._running.set()
        try:
            while not stop.is_set():
                try:
                    self._step()
                except ConnectionLost as exc:
                    self._restore_connection(exc)
            self._stop("shutdown")
            self._come_to_rest()
        finally:
            self._ended.set()
            self._running.clear()
            self._refuse_pending_commands()
            self.command_rest()

    def command_rest(self) -> None:
        """``speedStop`` at the acceleration limit. Never raises: it runs on every exit path.

        Read-only: nothing is sent (the robot was never commanded); the would-be command is zero.
        """
        if self.read_only:
            self._qdot_sent = np.zeros(6)
            return
        try:
            self.backend.stop_motion(self._limits.joint_acceleration_rad_s2)
        except Exception:  # the last safety action must not hide the error that led here
            self._logger.exception("commanding the robot to rest failed")

    def _step(self) -> None:
        self.backend.begin_cycle()
        cycle_start = time.perf_counter()
        if self._last_cycle_start is not None:
            self.statistics.record_period(cycle_start - self._last_cycle_start)
        self._last_cycle_start = cycle_start
        self._cycle()
        self.backend.end_cycle()

    def _cycle(self) -> None:
        reading = self.backend.read()
        now = time.monotonic()
        self._apply_commands(reading)
        compute_start = time.perf_counter()
        frame = self._kinematics.update(reading.q)
        qdot = self._control(reading, frame, now)
        self.statistics.record_compute(time.perf_counter() - compute_start)
        if qdot is not None:
            if not self.read_only:
                self.backend.send_joint_velocity(qdot, self._settings.speedj_acceleration_rad_s2)
            self._qdot_sent = qdot
        self._cycles_to_publish -= 1
        if self._cycles_to_publish <= 0:
            self._cycles_to_publish = self._settings.state_decimation
            self._publish_state(
                RobotSnapshot(
                    reading.stamp_ns,
                    reading.q,
                    reading.qdot,
                    frame.position,
                    frame.rotation,
                    self.mode,
                    reading.safety_stop,
                    qdot,
                    self.read_only,
                )
            )

    def _control(self, reading: JointReading, frame: FrameState, now: float) -> FloatArray | None:
        """The joint velocity to send this cycle, or ``None`` to send nothing."""
        if reading.safety_stop is not None:
            self._hold_for_safety_stop(reading.safety_stop)
            return None
        if self.mode == "fault":
            if not self.read_only:
                self.backend.recover()
            self.mode = "stopped"
            self._logger.warning("robot safety stop cleared; staying stopped until a resume command")
        if self.mode == "stopped":
            return self._brake(reading, frame)
        if self.mode == "moving":
            return self._track_move(reading, frame, now)
        return self._follow_twist(reading, frame, now)

    def _follow_twist(self, reading: JointReading, frame: FrameState, now: float) -> FloatArray:
        letter = self.twists.latest()
        if letter is None or now - letter.value.received_s > self._settings.command_timeout_s:
            if self.mode == "running":
                self.statistics.watchdog_trips += 1
                self._warn.warning(
                    "watchdog", f"no twist for {self._settings.command_timeout_s} s: ramping the joints to rest"
                )
            self.mode = "idle"
            return self._brake(reading, frame)
        self.mode = "running"
        source_ns = letter.value.source_stamp_ns
        if source_ns and source_ns != self._applied_source_ns:
            self._applied_source_ns = source_ns
            self.statistics.record_twist_applied((time.time_ns() - source_ns) / 1e6)
        command = limit_command(
            self._limits, reading.q, frame.position, frame.jacobian, letter.value.twist, self._qdot_sent, self._dt
        )
        self._note_limits(command.active)
        return command.qdot

    def _brake(self, reading: JointReading, frame: FrameState) -> FloatArray:
        command = brake_command(self._limits, reading.q, frame.position, frame.jacobian, self._qdot_sent, self._dt)
        self._note_limits(command.active)
        return command.qdot

    def _track_move(self, reading: JointReading, frame: FrameState, now: float) -> FloatArray | None:
        move = self._move
        assert move is not None, "mode 'moving' without a move"
        if self.backend.executes_moves:
            if self.backend.move_finished():
                self._finish_move(reading.q)
            return None
        if move.plan is None:
            # Plans are rest to rest: brake first if the arm was following twists.
            if np.any(self._qdot_sent):
                return self._brake(reading, frame)
            move.plan = plan_joint_move(reading.q, move.target, move.speed, move.acceleration)
            move.started_s = now
        elapsed = now - move.started_s
        q_ref, qdot_ref = move.plan.sample(elapsed)
        requested = qdot_ref + MOVE_POSITION_GAIN * (q_ref - reading.q)
        qdot, active = limit_joint_velocity(self._limits, reading.q, requested, self._qdot_sent, self._dt)
        self._note_limits(active)
        if elapsed >= move.plan.duration and (
            np.max(np.abs(move.target - reading.q)) <= MOVE_TOLERANCE_RAD
            or elapsed >= move.plan.duration + MOVE_SETTLE_TIMEOUT_S
        ):
            self._finish_move(reading.q)
        return qdot

    def _finish_move(self, q: FloatArray) -> None:
        assert self._move is not None
        error = float(np.max(np.abs(self._move.target - q)))
        if error > MOVE_TOLERANCE_RAD:
            self._logger.warning("move_to ended %.4f rad from its target", error)
        else:
            self._logger.info("move_to reached its target (%.5f rad)", error)
        self._move = None
        self.mode = "idle"

    def _hold_for_safety_stop(self, reason: str) -> None:
        if self.mode == "fault":
            return
        self._logger.error("robot safety stop (%s): motion halted until it is cleared and resumed", reason)
        self.statistics.safety_stops += 1
        self._move = None
        self.mode = "fault"
        self._qdot_sent = np.zeros(6)
        self.command_rest()

    def _restore_connection(self, lost: ConnectionLost) -> None:
        self.statistics.connection_losses += 1
        self._logger.error("%s: commanding rest and reconnecting", lost)
        self.mode = "fault"
        self._move = None
        self._qdot_sent = np.zeros(6)
        self.command_rest()
        if not self.backend.reconnect():
            raise RobotFault(f"{lost}; reconnecting failed") from lost
        # The outage is not a loop period; restart the timing.
        self._last_cycle_start = None
        self.mode = "stopped"
        self._logger.warning("reconnected; the robot stays stopped until a resume command")

    def _stop(self, reason: str) -> None:
        """Enter ``stopped`` (unless in a safety stop): cancel any move; the cycles ramp to rest."""
        if self.mode == "fault":
            return
        if self._move is not None and self.backend.executes_moves:
            self.command_rest()
        self._move = None
        if self.mode != "stopped":
            self._logger.info("stopping (%s)", reason)
        self.mode = "stopped"

    def _come_to_rest(self) -> None:
        """Run cycles until the ramp to rest is complete, and publish the final state."""
        ramp_cycles = math.ceil(self._limits.joint_speed_rad_s / self._limits.joint_acceleration_rad_s2 / self._dt)
        for _ in range(ramp_cycles + 1):
            if not np.any(self._qdot_sent):
                break
            self._step()
        self._cycles_to_publish = 0
        self._step()

    def _apply_commands(self, reading: JointReading) -> None:
        while True:
            try:
                pending = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                pending.resolve(*self._apply(pending.command, reading))
            except ConnectionLost:
                pending.resolve(False, "lost the connection to the robot")
                raise

    def _apply(self, command: RobotCommand, reading: JointReading) -> tuple[bool, str]:
        if command.action == "stop":
            self._stop("stop command")
            return True, "stopped: twists and moves are refused until resume"
        if command.action == "resume":
            if self.mode == "fault":
                return False, "the robot is in a safety stop: clear it on the teach pendant, then resume"
            if self.mode != "stopped":
                return True, f"not stopped (mode {self.mode}); nothing to resume"
            # Twists that arrived while stopped are not followed.
            self.twists.clear()
            self.mode = "idle"
            self._logger.info("resumed")
            return True, "resumed: following twists"
        return self._start_move(command, reading)

    def _start_move(self, command: RobotCommand, reading: JointReading) -> tuple[bool, str]:
        if self.read_only:
            return False, (
                "refused: the robot bridge is in read_only mode (a dry run): it reads the robot and never "
                "commands it; set read_only = false in its settings to move the robot"
            )
        if self.mode in ("stopped", "fault"):
            return False, f"the robot is {self.mode}: send resume first"
        if self._move is not None:
            return False, "a move is in progress: wait for it to end or send stop"
        target = self._start_q if command.joint_positions_rad is None else np.array(command.joint_positions_rad)
        problem = self._target_problem(target)
        if problem is not None:
            return False, problem
        speed = self._limits.joint_speed_rad_s * command.speed_scale
        acceleration = self._limits.joint_acceleration_rad_s2 * command.speed_scale
        if self.backend.executes_moves and not self.backend.start_move(target, speed, acceleration):
            return False, "the robot refused the joint move"
        self._move = _Move(target, speed, acceleration)
        self.mode = "moving"
        duration = plan_joint_move(reading.q, target, speed, acceleration).duration
        self._logger.info("move_to %s (about %.1f s)", np.round(target, 4).tolist(), duration)
        return True, f"moving to {np.round(target, 4).tolist()} in about {duration:.1f} s"

    def _target_problem(self, target: FloatArray) -> str | None:
        """Why a move_to target is refused, or ``None`` if it is within the joint limits and the workspace."""
        limits = self._limits
        lower = np.asarray(limits.joint_lower_rad) + limits.joint_position_margin_rad
        upper = np.asarray(limits.joint_upper_rad) - limits.joint_position_margin_rad
        outside = np.flatnonzero((target < lower) | (target > upper))
        if outside.size:
            joints = ", ".join(
                f"joint {i + 1} = {target[i]:.4f} not in [{lower[i]:.4f}, {upper[i]:.4f}]" for i in outside
            )
            return f"move_to target outside the joint limits (margin {limits.joint_position_margin_rad} rad): {joints}"
        position, _ = self._kinematics.camera_pose(target)
        region_lower, region_upper = camera_region(
            limits.min_camera_height_m, limits.arrays.workspace_lower_m, limits.arrays.workspace_upper_m
        )
        if np.any(position < region_lower) or np.any(position > region_upper):
            return (
                f"move_to target puts the camera at {np.round(position, 3).tolist()} m, outside the workspace "
                f"{region_lower.tolist()} .. {region_upper.tolist()} m"
            )
        return None

    def _note_limits(self, active: tuple[str, ...]) -> None:
        for name in active:
            self.statistics.active_limits[name] += 1
            self._warn.warning(
                f"limit:{name}", f"safety limit {name} active ({self.statistics.active_limits[name]} cycles so far)"
            )

    def _refuse_pending_commands(self) -> None:
        while True:
            try:
                self._commands.get_nowait().resolve(False, "the robot loop has stopped")
            except queue.Empty:
                return
