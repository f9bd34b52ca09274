"""A real UR5e over RTDE: ``speedJ`` inside ``initPeriod()``/``waitPeriod()``, ``moveJ`` for joint moves.

``rtde_control`` and ``rtde_receive`` (package ``ur-rtde``) are imported only
when this backend connects, so the bridge runs with the simulator on a
machine without them. The interfaces are created by factories given to the
backend, which is how the tests substitute a fake robot.

Read-only (the bridge's ``read_only`` dry run): only the receive interface
is opened. The control interface, which uploads ur_rtde's control script to
the controller and is the only way this backend can move the arm, is never
created, so no bug in the loop can move the robot; the cycles are paced by
the host clock instead of the script's ``initPeriod()``/``waitPeriod()``. The
receive interface also works with an e-series in local mode.
"""

from __future__ import annotations

import importlib
import logging
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from laif.common.errors import SettingsError
from laif.services.robot_bridge.backend import (
    ClockPacer,
    ConnectionLost,
    JointReading,
    ReadOnlyViolation,
    RobotBackend,
    RobotFault,
)
from laif.services.robot_bridge.ur_rtde.config import URRTDEBackendConfig

#: UR safety modes (``getSafetyMode``) in which the arm may move; every other one holds it.
MOVABLE_SAFETY_MODES = {1: "NORMAL", 2: "REDUCED"}
SAFETY_MODE_NAMES = {
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
    10: "VALIDATE_JOINT_ID",
    11: "UNDEFINED_SAFETY_MODE",
    12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
    13: "SYSTEM_THREE_POSITION_ENABLING_STOP",
}


class ControlInterface(Protocol):
    """The part of ``rtde_control.RTDEControlInterface`` the backend uses."""

    def initPeriod(self) -> Any: ...
    def waitPeriod(self, t_cycle_start: Any) -> None: ...
    def speedJ(self, qd: list[float], acceleration: float, time: float) -> bool: ...
    def speedStop(self, a: float) -> bool: ...
    def moveJ(self, q: list[float], speed: float, acceleration: float, asynchronous: bool) -> bool: ...
    def stopJ(self, a: float, asynchronous: bool) -> None: ...
    def getAsyncOperationProgress(self) -> int: ...
    def setWatchdog(self, min_frequency: float) -> bool: ...
    def kickWatchdog(self) -> bool: ...
    def isConnected(self) -> bool: ...
    def isProgramRunning(self) -> bool: ...
    def reconnect(self) -> bool: ...
    def reuploadScript(self) -> bool: ...
    def stopScript(self) -> None: ...
    def disconnect(self) -> None: ...


class ReceiveInterface(Protocol):
    """The part of ``rtde_receive.RTDEReceiveInterface`` the backend uses."""

    def getTimestamp(self) -> float: ...
    def getActualQ(self) -> list[float]: ...
    def getActualQd(self) -> list[float]: ...
    def getSafetyMode(self) -> int: ...
    def isConnected(self) -> bool: ...
    def reconnect(self) -> bool: ...
    def disconnect(self) -> None: ...


#: ``(host, frequency_hz) -> interface``: opens one RTDE interface.
ReceiveFactory = Callable[[str, float], ReceiveInterface]
ControlFactory = Callable[[str, float], ControlInterface]
#: Busy-wait before each cycle deadline of a read-only backend (paced by the host clock), s.
READ_ONLY_SPIN_S = 0.0002


def _ur_rtde_module(name: str) -> Any:
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise SettingsError(
            f'backend.type = "ur_rtde" needs the ur-rtde package ({exc}): install the robot extra, '
            "pip install 'laif[robot]'"
        ) from exc


def open_rtde_receive(host: str, frequency_hz: float) -> ReceiveInterface:
    """ur_rtde's receive interface; raises :class:`SettingsError` naming the extra when ur-rtde is missing."""
    receive: ReceiveInterface = _ur_rtde_module("rtde_receive").RTDEReceiveInterface(host, frequency_hz)
    return receive


def open_rtde_control(host: str, frequency_hz: float) -> ControlInterface:
    """ur_rtde's control interface (it uploads the control script); :class:`SettingsError` without ur-rtde."""
    control: ControlInterface = _ur_rtde_module("rtde_control").RTDEControlInterface(host, frequency_hz)
    return control


class URRTDEBackend(RobotBackend):
    """UR5e over RTDE.

    Every RTDE failure (an exception from the interfaces, ``isConnected()``
    false, a robot state that stopped updating, ``speedJ`` refused outside a
    safety stop) is raised as :class:`ConnectionLost`, so the loop commands
    rest and tries :meth:`reconnect`.

    Parameters
    ----------
    config : URRTDEBackendConfig
    period_s : float
        Loop period, s; the RTDE frequency is its inverse.
    open_receive, open_control : callable, optional
        Factories of the two interfaces; :func:`open_rtde_receive` and :func:`open_rtde_control` by default.
    read_only : bool, optional
        A dry run: ``open_control`` is never called (module docstring).
    """

    name = "ur_rtde"
    executes_moves = True

    def __init__(
        self,
        config: URRTDEBackendConfig,
        period_s: float,
        open_receive: ReceiveFactory = open_rtde_receive,
        open_control: ControlFactory = open_rtde_control,
        read_only: bool = False,
    ) -> None:
        self.read_only = read_only
        self._config = config
        self._period_s = period_s
        self._open_receive = open_receive
        self._open_control = open_control
        self._pacer = ClockPacer(period_s, READ_ONLY_SPIN_S)
        self._control: ControlInterface | None = None
        self._receive: ReceiveInterface | None = None
        self._cycle_start: Any = None
        self._moving = False
        # The controller's timestamp of the last state and when (host monotonic time) it last advanced.
        self._robot_stamp: float | None = None
        self._robot_stamp_advanced = 0.0
        self._logger = logging.getLogger("laif.robot-bridge.ur_rtde")

    def connect(self) -> None:
        host, frequency_hz = self._config.host, 1.0 / self._period_s
        try:
            # Receive first, so the robot state is flowing before the control script starts.
            self._receive = self._open_receive(host, frequency_hz)
            if not self.read_only:
                self._control = self._open_control(host, frequency_hz)
        except RuntimeError as exc:
            self.disconnect()
            raise RobotFault(f"cannot connect to the UR controller at {host}: {exc}") from exc
        if self.read_only:
            self._logger.warning(
                "read-only: connected to the UR controller at %s for reading only (no control "
                "interface: the arm cannot be moved from here)",
                host,
            )
            return
        self._arm_watchdog()
        self._logger.info("connected to the UR controller at %s", host)

    def disconnect(self) -> None:
        control, receive = self._control, self._receive
        self._control = self._receive = None
        closing = [] if control is None else [control.stopScript, control.disconnect]
        closing += [] if receive is None else [receive.disconnect]
        for close in closing:
            try:
                close()
            except RuntimeError as exc:  # the connection may already be gone
                self._logger.warning("while disconnecting: %s", exc)

    def begin_cycle(self) -> None:
        if self.read_only:
            return
        self._cycle_start = self._call(self._control_interface().initPeriod)

    def end_cycle(self) -> None:
        if self.read_only:
            self._pacer.wait()
            return
        control = self._control_interface()
        if self._config.watchdog_min_frequency_hz is not None:
            self._call(control.kickWatchdog)
        self._call(control.waitPeriod, self._cycle_start)

    def read(self) -> JointReading:
        receive = self._receive_interface()
        connected = self._call(receive.isConnected) and (
            self.read_only or self._call(self._control_interface().isConnected)
        )
        if not connected:
            raise ConnectionLost(f"RTDE connection to {self._config.host} lost")
        self._check_fresh(self._call(receive.getTimestamp))
        q = self._call(receive.getActualQ)
        qdot = self._call(receive.getActualQd)
        mode = self._call(receive.getSafetyMode)
        stamp_ns = time.time_ns()
        safety_stop = None if mode in MOVABLE_SAFETY_MODES else SAFETY_MODE_NAMES.get(mode, f"safety mode {mode}")
        return JointReading(np.asarray(q, dtype=float), np.asarray(qdot, dtype=float), stamp_ns, safety_stop)

    def send_joint_velocity(self, qdot: ArrayLike, acceleration: float) -> None:
        if self.read_only:
            raise ReadOnlyViolation("speedJ reached the read-only ur_rtde backend (it has no control interface)")
        control, receive = self._control_interface(), self._receive_interface()
        command = np.asarray(qdot, dtype=float).tolist()
        if self._call(control.speedJ, command, float(acceleration), self._period_s):
            return
        # A safety stop since this cycle's read refuses speedJ too; the next read() reports it.
        if self._call(receive.getSafetyMode) not in MOVABLE_SAFETY_MODES:
            return
        raise ConnectionLost("speedJ was refused (is the RTDE control script still running?)")

    def stop_motion(self, deceleration: float) -> None:
        if self.read_only:
            return  # no control script runs: nothing of ours can move the arm
        control = self._control_interface()
        if self._moving:
            # An asynchronous moveJ is stopped with stopJ; speedStop addresses speedJ.
            self._moving = False
            self._call(control.stopJ, float(deceleration), False)
        else:
            self._call(control.speedStop, float(deceleration))

    def reconnect(self) -> bool:
        self._moving = False
        attempts = self._config.reconnect_attempts
        for attempt in range(1, attempts + 1):
            time.sleep(self._config.reconnect_delay_s)
            try:
                if self._reconnect_once():
                    self._logger.info("reconnected to %s", self._config.host)
                    return True
                problem = "the interfaces' reconnect() returned False"
            except (RuntimeError, ConnectionLost) as exc:
                problem = str(exc)
            self._logger.warning("reconnect attempt %d/%d failed: %s", attempt, attempts, problem)
        return False

    def recover(self) -> None:
        if self.read_only:
            return
        control = self._control_interface()
        # After a protective stop the controller has stopped the RTDE control script.
        if not self._call(control.isProgramRunning) and not self._call(control.reuploadScript):
            raise ConnectionLost("could not restart the RTDE control script after the safety stop")

    def start_move(self, q: ArrayLike, speed: float, acceleration: float) -> bool:
        if self.read_only:
            raise ReadOnlyViolation("moveJ reached the read-only ur_rtde backend (it has no control interface)")
        target = np.asarray(q, dtype=float).tolist()
        self._moving = bool(
            self._call(self._control_interface().moveJ, target, float(speed), float(acceleration), True)
        )
        return self._moving

    def move_finished(self) -> bool:
        if self._moving and self._call(self._control_interface().getAsyncOperationProgress) < 0:
            self._moving = False
        return not self._moving

    def _check_fresh(self, robot_stamp: float) -> None:
        """Raise ConnectionLost if the controller's state timestamp has stood still too long."""
        now = time.monotonic()
        if robot_stamp != self._robot_stamp:
            self._robot_stamp, self._robot_stamp_advanced = robot_stamp, now
        elif now - self._robot_stamp_advanced > self._config.max_stale_reading_s:
            self._robot_stamp = None  # measure afresh after a reconnect
            raise ConnectionLost(
                f"the robot state from {self._config.host} has not updated for {self._config.max_stale_reading_s} s"
            )

    def _reconnect_once(self) -> bool:
        if not self._receive_interface().reconnect():
            return False
        if self.read_only:
            return True
        if not self._control_interface().reconnect():
            return False
        self._arm_watchdog()
        return True

    def _arm_watchdog(self) -> None:
        if self._config.watchdog_min_frequency_hz is not None:
            self._call(self._control_interface().setWatchdog, self._config.watchdog_min_frequency_hz)

    def _receive_interface(self) -> ReceiveInterface:
        if self._receive is None:
            raise ConnectionLost(f"not connected to {self._config.host}")
        return self._receive

    def _control_interface(self) -> ControlInterface:
        if self.read_only:
            raise ReadOnlyViolation("the read-only ur_rtde backend has no control interface")
        if self._control is None:
            raise ConnectionLost(f"not connected to {self._config.host}")
        return self._control

    def _call(self, method: Callable[..., Any], *args: Any) -> Any:
        """Call an RTDE method, turning its RuntimeError (ur_rtde's C++ exceptions) into ConnectionLost."""
        try:
            return method(*args)
        except RuntimeError as exc:
            raise ConnectionLost(f"RTDE call {method.__name__} failed: {exc}") from exc
