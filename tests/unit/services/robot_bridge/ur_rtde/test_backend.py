"""The ur_rtde backend in the robot loop, against a fake UR controller behind the two RTDE interfaces.

The fake (``tests/fakes/ur_rtde.py``) records every call and integrates ``speedJ`` like an ideal arm;
tests drop its connection, raise its safety stop or break a reading, and
check what the loop sent: ``speedJ`` within the limits, ``speedStop`` on
every failure path, ``moveJ``/``stopJ`` for joint moves; in read-only mode
(the dry run) that the control interface is never even opened while the
would-be velocities are those the commanding loop sends; and the bridge service on the fake robot, as a
process (for the SIGTERM tests).
"""

from __future__ import annotations

import importlib.util
import logging
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest

from fakes.ur_rtde import PERIOD_S, START, FakeUR, fake_backend
from laif.common.errors import SettingsError
from laif.common.messages import RobotCommand
from laif.common.reference import REFERENCE_STARTS
from laif.services.robot_bridge.backend import RobotFault
from laif.services.robot_bridge.config import LoopSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.loop import RobotLoop, RobotSnapshot
from laif.services.robot_bridge.safety import ACCELERATION_TOLERANCE, SafetyLimits
from laif.services.robot_bridge.ur_rtde.backend import URRTDEBackend
from laif.services.robot_bridge.ur_rtde.config import URRTDEBackendConfig
from support.waiting import wait_for

LIMITS = SafetyLimits()
LOOP = LoopSettings()
TWIST = np.array([0.03, -0.02, 0.02, 0.0, 0.0, 0.1])
#: What the receive interface records; every other recorded call needs the control interface.
RECEIVE_CALLS = {"open_receive", "receive.reconnect", "receive.disconnect"}


class RunningLoop:
    """A robot loop on the fake robot, run in a thread."""

    def __init__(
        self,
        robot: FakeUR,
        read_only: bool = False,
        settings: LoopSettings = LOOP,
        before_start: Callable[[RobotLoop], None] = lambda _loop: None,
    ) -> None:
        self.robot = robot
        self.snapshots: list[RobotSnapshot] = []
        self.backend = fake_backend(robot, read_only)
        self.backend.connect()
        self.loop = RobotLoop(
            self.backend,
            UR5eKinematics(),
            LIMITS,
            settings,
            START,
            self.snapshots.append,
            logging.getLogger("test.robot-loop"),
            read_only=read_only,
        )
        before_start(self.loop)
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run)
        self.thread.start()
        assert wait_for(lambda: bool(self.snapshots))

    def _run(self) -> None:
        try:
            self.loop.run(self.stop)
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            self.error = exc

    def stream(self, twist: np.ndarray, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.loop.post_twist(twist)
            time.sleep(0.01)  # a 100 Hz stream

    def command(self, action: str, **fields: Any) -> tuple[bool, str]:
        reply = self.loop.execute(RobotCommand(stamp_ns=time.time_ns(), action=action, **fields))
        return reply.ok, reply.message

    def finish(self) -> None:
        self.stop.set()
        self.thread.join(3.0)
        assert not self.thread.is_alive()
        self.backend.disconnect()


@contextmanager
def running_loop(robot: FakeUR, **options: Any) -> Iterator[RunningLoop]:
    running = RunningLoop(robot, **options)
    try:
        yield running
    finally:
        if running.thread.is_alive():
            running.finish()


def speed_commands(calls: list[tuple[str, tuple[Any, ...]]]) -> list[np.ndarray]:
    return [np.array(args[0]) for name, args in calls if name == "speedJ"]


def moving(robot: FakeUR) -> bool:
    speeds = speed_commands(robot.calls[-20:])
    return bool(speeds) and float(np.abs(speeds[-1]).max()) > 0.0


def test_speedj_follows_the_twist_within_the_limits_and_shutdown_ends_with_speed_stop() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.4)
        running.finish()
    assert robot.calls[:2] == [
        ("open_receive", ("ur-fake", 1.0 / PERIOD_S)),
        ("open_control", ("ur-fake", 1.0 / PERIOD_S)),
    ]
    assert ("setWatchdog", (10.0,)) in robot.calls
    speeds = [(args[0], args[1], args[2]) for name, args in robot.calls if name == "speedJ"]
    assert len(speeds) > 100
    previous = np.zeros(6)
    for qd, acceleration, dt in speeds:
        assert len(qd) == 6 and acceleration == LOOP.speedj_acceleration_rad_s2 and dt == PERIOD_S
        assert np.abs(qd).max() <= LIMITS.joint_speed_rad_s
        # Away from every limit the loop itself bounds the acceleration.
        assert np.abs(np.subtract(qd, previous)).max() <= LIMITS.joint_acceleration_rad_s2 * PERIOD_S * (
            1 + ACCELERATION_TOLERANCE
        )
        previous = np.array(qd)
    assert max(np.abs(qd).max() for qd, _, _ in speeds) > 0.01
    # Every cycle is paced by the robot and kicks its watchdog.
    assert robot.count("initPeriod") == robot.count("waitPeriod") == robot.count("kickWatchdog")
    # The shutdown ramps the speed command to zero, then speedStop, then the script and connections close.
    motion = robot.motion_calls()
    assert motion[-1] == ("speedStop", (LIMITS.joint_acceleration_rad_s2,))
    assert np.all(speed_commands(motion)[-1] == 0.0)
    assert [name for name, _ in robot.calls[-3:]] == ["stopScript", "disconnect", "receive.disconnect"]


def test_an_exception_in_the_loop_ends_with_speed_stop() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.2)
        assert moving(robot)
        robot.broken_reading = [float("nan")] * 6  # kinematics refuses a non-finite reading
        running.thread.join(2.0)
        assert isinstance(running.error, ValueError)
        assert robot.motion_calls()[-1] == ("speedStop", (LIMITS.joint_acceleration_rad_s2,))
        assert running.loop.execute(RobotCommand(stamp_ns=1, action="resume")).ok is False


def test_a_lost_connection_issues_speed_stop_reconnects_and_stays_stopped_until_resume() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.2)
        robot.connected = False
        assert wait_for(lambda: robot.count("reconnect") > 0)
        assert wait_for(lambda: running.loop.mode == "stopped")
        lost_at = robot.calls.index(("reconnect", ()))
        assert ("speedStop", (LIMITS.joint_acceleration_rad_s2,)) in robot.calls[:lost_at]
        assert running.loop.status()["connection_losses"] == 1
        # Twists are ignored until the operator resumes.
        running.stream(TWIST, 0.1)
        assert not moving(robot)
        assert running.command("resume")[0]
        running.stream(TWIST, 0.2)
        assert moving(robot)


def test_a_robot_state_that_stops_updating_counts_as_a_lost_connection() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.2)
        robot.frozen_timestamp = 42.0
        assert wait_for(lambda: robot.count("receive.reconnect") > 0)
        lost_at = robot.calls.index(("receive.reconnect", ()))
        assert ("speedStop", (LIMITS.joint_acceleration_rad_s2,)) in robot.calls[:lost_at]
        robot.frozen_timestamp = None
        assert wait_for(lambda: running.loop.mode == "stopped")


def test_a_connection_that_cannot_be_restored_ends_the_loop_with_a_fault_after_speed_stop() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.2)
        robot.reconnectable = False
        robot.connected = False
        running.thread.join(2.0)
        assert isinstance(running.error, RobotFault)
        assert robot.count("speedStop") >= 1
        assert robot.count("receive.reconnect") == 2
        assert robot.motion_calls()[-1][0] == "speedStop"


def test_a_protective_stop_issues_speed_stop_and_holds_until_cleared_and_resumed() -> None:
    robot = FakeUR(START)
    with running_loop(robot) as running:
        running.stream(TWIST, 0.2)
        assert moving(robot)
        triggered = len(robot.calls)
        robot.safety_mode = 3  # PROTECTIVE_STOP
        robot.program_running = False
        assert wait_for(lambda: running.loop.mode == "fault")
        running.stream(TWIST, 0.2)
        after = [name for name, _ in robot.calls[triggered:]]
        assert "speedStop" in after
        assert "speedJ" not in after[after.index("speedStop") :]
        assert running.snapshots[-1].safety_stop == "PROTECTIVE_STOP"
        ok, message = running.command("resume")
        assert not ok and "safety stop" in message
        robot.safety_mode = 1
        assert wait_for(lambda: running.loop.mode == "stopped")
        assert robot.count("reuploadScript") == 1
        assert running.command("resume")[0]
        running.stream(TWIST, 0.2)
        assert moving(robot)
        assert running.loop.status()["safety_stops"] == 1


def test_move_to_runs_movej_on_the_robot_and_stop_cancels_it_with_stopj() -> None:
    robot = FakeUR(START)
    target = REFERENCE_STARTS[0]
    with running_loop(robot) as running:
        ok, message = running.command("move_to", joint_positions_rad=target, speed_scale=0.5)
        assert ok, message
        assert robot.motion_calls()[-1] == (
            "moveJ",
            (list(target), 0.5 * LIMITS.joint_speed_rad_s, 0.5 * LIMITS.joint_acceleration_rad_s2, True),
        )
        assert running.loop.mode == "moving"
        assert wait_for(lambda: running.loop.mode == "idle")
        assert wait_for(lambda: np.allclose(running.snapshots[-1].q, target))
        beyond = list(START)
        beyond[0] = LIMITS.joint_upper_rad[0] - LIMITS.joint_position_margin_rad / 2
        ok, message = running.command("move_to", joint_positions_rad=tuple(beyond))
        assert not ok and "joint limits" in message
        ok, _ = running.command("move_to", joint_positions_rad=tuple(START))
        assert ok and running.loop.mode == "moving"
        assert running.command("stop")[0]
        assert running.loop.mode == "stopped"
        motion = robot.motion_calls()
        last_move = max(i for i, (name, _) in enumerate(motion) if name == "moveJ")
        assert motion[last_move + 1] == ("stopJ", (LIMITS.joint_acceleration_rad_s2, False))
        assert all(np.all(qd == 0.0) for qd in speed_commands(motion[last_move:]))


def receive_only(robot: FakeUR) -> bool:
    """Whether the robot saw nothing but the receive interface (so no command could have reached it)."""
    return {name for name, _ in list(robot.calls)} <= RECEIVE_CALLS


def test_read_only_opens_only_the_receive_interface_and_never_commands_the_robot() -> None:
    robot = FakeUR(START)
    with running_loop(robot, read_only=True) as running:
        running.stream(TWIST, 0.3)
        following = [s for s in running.snapshots if s.mode == "running"]
        assert len(following) > 50 and max(np.abs(s.command).max() for s in following) > 0.01
        assert all(s.read_only for s in running.snapshots) and running.loop.status()["read_only"] is True
        np.testing.assert_array_equal(running.snapshots[-1].q, START)  # the arm never moved
        ok, message = running.command("move_to", joint_positions_rad=REFERENCE_STARTS[0])
        assert not ok and "read_only" in message, message
        # stop and resume act on the would-be commands only.
        running.stream(TWIST, 0.1)
        assert running.command("stop")[0] and running.loop.mode == "stopped"
        assert wait_for(lambda: not np.any(running.snapshots[-1].command))
        assert running.command("resume")[0]
        # A protective stop: held and cleared to stopped, without re-uploading a control script.
        robot.safety_mode = 3
        robot.program_running = False
        assert wait_for(lambda: running.loop.mode == "fault")
        assert running.snapshots[-1].command is None
        robot.safety_mode = 1
        assert wait_for(lambda: running.loop.mode == "stopped")
        # A lost connection: only the receive interface reconnects.
        robot.connected = False
        assert wait_for(lambda: robot.count("receive.reconnect") > 0)
        assert wait_for(lambda: running.loop.mode == "stopped")
        assert running.loop.status()["connection_losses"] == 1
        running.finish()
    assert receive_only(robot), sorted({name for name, _ in robot.calls} - RECEIVE_CALLS)
    assert robot.count("open_receive") == 1 and robot.count("open_control") == 0 and not robot.motion_calls()
    assert robot.calls[-1] == ("receive.disconnect", ())


def test_read_only_would_be_velocities_are_what_the_commanding_loop_sends() -> None:
    # The commanding loop drives an arm that records speedJ and stays put, so both loops read the same joints
    # every cycle; the twist is posted before either starts and stays fresh (a long watchdog timeout).
    fresh_for_a_minute = LoopSettings(command_timeout_s=60.0)

    def twist_waiting(loop: RobotLoop) -> None:
        loop.post_twist(TWIST)

    cycles = 250
    frozen = FakeUR(START)
    frozen.frozen_arm = True
    with running_loop(frozen, settings=fresh_for_a_minute, before_start=twist_waiting) as commanding:
        assert wait_for(lambda: len(speed_commands(frozen.calls)) > cycles + 10)
        commanding.finish()
    dry = FakeUR(START)
    with running_loop(dry, read_only=True, settings=fresh_for_a_minute, before_start=twist_waiting) as reading:
        assert wait_for(lambda: len(reading.snapshots) > cycles + 10)
        reading.finish()
    sent = [qd for qd in speed_commands(frozen.calls) if np.any(qd)][:cycles]
    would = [s.command for s in reading.snapshots if s.command is not None and np.any(s.command)][:cycles]
    assert len(sent) == len(would) == cycles
    # The acceleration ramp and the steady command, cycle for cycle, to the last bit.
    np.testing.assert_array_equal(np.array(would), np.array(sent))
    assert np.abs(sent[-1]).max() > 0.05 and np.abs(sent[0]).max() < np.abs(sent[-1]).max()
    assert receive_only(dry)


@pytest.mark.skipif(importlib.util.find_spec("rtde_control") is not None, reason="ur-rtde is installed")
def test_the_backend_names_the_robot_extra_when_ur_rtde_is_missing() -> None:
    backend = URRTDEBackend(URRTDEBackendConfig(type="ur_rtde", host="192.0.2.1"), PERIOD_S)
    with pytest.raises(SettingsError, match=r"ur-rtde.*laif\[robot\]"):
        backend.connect()
