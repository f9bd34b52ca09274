"""A fake UR controller behind the two RTDE interfaces, for the ur_rtde backend's tests without a robot.

:class:`FakeUR` records every call and integrates ``speedJ`` like an ideal arm;
the tests drop its connection, raise its safety stop or break a reading.
:func:`fake_backend` is the ur_rtde backend on it. Run as a module
(``python -m fakes.ur_rtde SETTINGS CALLS`` from tests/), this is the bridge
service with the fake robot, writing the robot's call log to ``CALLS`` when it
exits (for the SIGTERM tests).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from laif.common.reference import REFERENCE_STARTS
from laif.services.robot_bridge.backend import RobotBackend
from laif.services.robot_bridge.config import SERVICE_NAME
from laif.services.robot_bridge.service import RobotBridgeService
from laif.services.robot_bridge.ur_rtde.backend import URRTDEBackend
from laif.services.robot_bridge.ur_rtde.config import URRTDEBackendConfig

#: The controller's cycle, s.
PERIOD_S = 0.002
#: Where the fake arm starts.
START = np.array(REFERENCE_STARTS[1])
#: RTDE calls that command motion (the rest read state or manage the connection).
MOTION_CALLS = {"speedJ", "speedStop", "moveJ", "stopJ"}
#: getAsyncOperationProgress polls before the fake's moveJ has arrived.
MOVE_POLLS = 25


class FakeUR:
    """A UR controller as seen through RTDE: an ideal arm, a call log, and switches for failures."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)
        self.qd = np.zeros(6)
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.connected = True
        self.reconnectable = True
        self.safety_mode = 1
        self.program_running = True
        self.broken_reading: list[float] | None = None
        self.frozen_timestamp: float | None = None
        # An arm that records speedJ but does not move (so two loops see the same joints every cycle).
        self.frozen_arm = False
        self._move_target: np.ndarray | None = None
        self._move_polls = 0

    def open_receive(self, host: str, frequency_hz: float) -> FakeReceive:
        self.record("open_receive", host, frequency_hz)
        return FakeReceive(self)

    def open_control(self, host: str, frequency_hz: float) -> FakeControl:
        self.record("open_control", host, frequency_hz)
        return FakeControl(self)

    def record(self, name: str, *args: Any) -> None:
        self.calls.append((name, args))

    def require_connection(self) -> None:
        if not self.connected:
            raise RuntimeError("RTDE connection lost")

    def motion_calls(self) -> list[tuple[str, tuple[Any, ...]]]:
        return [call for call in list(self.calls) if call[0] in MOTION_CALLS]

    def count(self, name: str) -> int:
        return sum(1 for call in list(self.calls) if call[0] == name)


class FakeControl:
    def __init__(self, robot: FakeUR) -> None:
        self.robot = robot

    def initPeriod(self) -> float:
        self.robot.record("initPeriod")
        return time.perf_counter()

    def waitPeriod(self, t_cycle_start: float) -> None:
        self.robot.record("waitPeriod")
        time.sleep(max(0.0, t_cycle_start + PERIOD_S - time.perf_counter()))  # the controller's 2 ms clock

    def speedJ(self, qd: list[float], acceleration: float, time: float) -> bool:
        robot = self.robot
        robot.record("speedJ", list(qd), acceleration, time)
        robot.require_connection()
        if robot.safety_mode != 1:
            return False
        if robot.frozen_arm:
            return True
        robot.qd = np.array(qd)
        robot.q = robot.q + robot.qd * time
        return True

    def speedStop(self, a: float) -> bool:
        self.robot.record("speedStop", a)
        self.robot.require_connection()
        self.robot.qd = np.zeros(6)
        return True

    def moveJ(self, q: list[float], speed: float, acceleration: float, asynchronous: bool) -> bool:
        self.robot.record("moveJ", list(q), speed, acceleration, asynchronous)
        self.robot.require_connection()
        self.robot._move_target = np.array(q)
        self.robot._move_polls = 0
        return True

    def stopJ(self, a: float, asynchronous: bool) -> None:
        self.robot.record("stopJ", a, asynchronous)
        self.robot.require_connection()
        self.robot._move_target = None

    def getAsyncOperationProgress(self) -> int:
        robot = self.robot
        robot.require_connection()
        if robot._move_target is None:
            return -1
        # The arm arrives one poll before the controller reports the move done.
        robot._move_polls += 1
        if robot._move_polls == MOVE_POLLS - 1:
            robot.q = robot._move_target
        if robot._move_polls >= MOVE_POLLS:
            robot._move_target = None
            return -1
        return robot._move_polls

    def setWatchdog(self, min_frequency: float) -> bool:
        self.robot.record("setWatchdog", min_frequency)
        return True

    def kickWatchdog(self) -> bool:
        self.robot.record("kickWatchdog")
        return True

    def isConnected(self) -> bool:
        return self.robot.connected

    def isProgramRunning(self) -> bool:
        return self.robot.program_running

    def reconnect(self) -> bool:
        self.robot.record("reconnect")
        self.robot.connected = self.robot.reconnectable
        return self.robot.connected

    def reuploadScript(self) -> bool:
        self.robot.record("reuploadScript")
        self.robot.program_running = True
        return True

    def stopScript(self) -> None:
        self.robot.record("stopScript")

    def disconnect(self) -> None:
        self.robot.record("disconnect")


class FakeReceive:
    def __init__(self, robot: FakeUR) -> None:
        self.robot = robot

    def getTimestamp(self) -> float:
        return self.robot.frozen_timestamp or time.monotonic()

    def getActualQ(self) -> list[float]:
        self.robot.require_connection()
        return self.robot.broken_reading or self.robot.q.tolist()

    def getActualQd(self) -> list[float]:
        self.robot.require_connection()
        return self.robot.qd.tolist()

    def getSafetyMode(self) -> int:
        return self.robot.safety_mode

    def isConnected(self) -> bool:
        return self.robot.connected

    def reconnect(self) -> bool:
        self.robot.record("receive.reconnect")
        self.robot.connected = self.robot.reconnectable
        return self.robot.connected

    def disconnect(self) -> None:
        self.robot.record("receive.disconnect")


def fake_backend(robot: FakeUR, read_only: bool = False) -> URRTDEBackend:
    config = URRTDEBackendConfig(type="ur_rtde", host="ur-fake", reconnect_attempts=2, reconnect_delay_s=0.0)
    return URRTDEBackend(
        config, PERIOD_S, open_receive=robot.open_receive, open_control=robot.open_control, read_only=read_only
    )


class FakeRobotBridge(RobotBridgeService):
    """The bridge service on a fake UR; writes the robot's call log to ``calls_path`` when it exits."""

    calls_path: Path

    def create_backend(self) -> RobotBackend:
        self.robot = FakeUR(START)
        return fake_backend(self.robot, self.settings.read_only)

    def shutdown(self) -> None:
        super().shutdown()
        self.calls_path.write_text(json.dumps(self.robot.calls))


if __name__ == "__main__":
    from laif.common.service import configure_logging, load_settings, run_service
    from laif.services.robot_bridge.config import RobotBridgeSettings

    bridge_settings = load_settings(RobotBridgeSettings, SERVICE_NAME, Path(sys.argv[1]))
    FakeRobotBridge.calls_path = Path(sys.argv[2])
    configure_logging(bridge_settings.log_level)
    sys.exit(run_service(FakeRobotBridge, bridge_settings))
