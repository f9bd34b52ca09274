"""What the robot loop needs from a robot: the abstract backend, its reading, its errors, clock pacing.

A backend is one robot connection (a simulated UR5e or a real one over
RTDE). The loop calls, once per cycle::

    begin_cycle(); read(); ...compute...; send_joint_velocity(qdot, a); end_cycle()

``begin_cycle``/``end_cycle`` belong to the backend because the pacing does:
ur_rtde paces with the robot's own ``initPeriod()``/``waitPeriod()``, a
simulation with the host clock (:class:`ClockPacer`).

A *read-only* backend (the bridge's ``read_only`` dry run) reads the robot
and cannot command it: the loop never calls its motion methods, and if a bug
did, :meth:`RobotBackend.send_joint_velocity` and
:meth:`RobotBackend.start_move` raise :class:`ReadOnlyViolation` (ur_rtde has
no control interface to send them on: it never opened one) and
:meth:`RobotBackend.stop_motion` does nothing (a robot this bridge never
commanded has no command of ours to stop).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

from numpy.typing import ArrayLike

from laif.common.errors import LaifError
from laif.common.geometry import FloatArray


class JointReading(NamedTuple):
    """One sample of the robot.

    Attributes
    ----------
    q : (6,) array
        Measured joint positions, rad.
    qdot : (6,) array
        Measured joint velocities, rad/s.
    stamp_ns : int
        Host time of the sample, ns since the UNIX epoch.
    safety_stop : str or None
        Why the robot's own safety system holds it (protective stop,
        emergency stop, ...), ``None`` when it may move.
    """

    q: FloatArray
    qdot: FloatArray
    stamp_ns: int
    safety_stop: str | None = None


class RobotFault(LaifError):
    """The robot cannot be commanded any more (e.g. lost for good); the loop ends after commanding rest."""


class ConnectionLost(RobotFault):
    """The connection to the robot dropped; the loop may try :meth:`RobotBackend.reconnect`."""


class ReadOnlyViolation(RobotFault):
    """A motion command reached a read-only backend (a bug: the loop never sends one in read-only mode)."""


class RobotBackend(ABC):
    """A robot the loop can command in joint velocity.

    ``executes_moves`` tells the loop whether :meth:`start_move` runs a joint
    move on the robot (ur_rtde ``moveJ``); otherwise the loop interpolates
    the move itself and sends it as joint velocities.
    """

    name: ClassVar[str]
    executes_moves: ClassVar[bool] = False
    #: Set by a backend opened for a dry run: it reads the robot and never commands it.
    read_only: bool = False

    @abstractmethod
    def connect(self) -> None:
        """Open the connection; the robot stays at rest."""

    @abstractmethod
    def disconnect(self) -> None:
        """Close the connection (after the loop commanded rest). Safe to call when not connected."""

    def begin_cycle(self) -> None:  # noqa: B027 - optional: by default a cycle needs no start
        """Mark the start of a control cycle (ur_rtde ``initPeriod``)."""

    @abstractmethod
    def end_cycle(self) -> None:
        """Wait until the next cycle is due."""

    @abstractmethod
    def read(self) -> JointReading:
        """Sample the joints. Raises :class:`ConnectionLost` if the robot is gone."""

    @abstractmethod
    def send_joint_velocity(self, qdot: ArrayLike, acceleration: float) -> None:
        """``speedJ``: accelerate (leading axis, rad/s^2) towards ``qdot`` (6,), rad/s."""

    @abstractmethod
    def stop_motion(self, deceleration: float) -> None:
        """``speedStop``: decelerate every joint to rest (leading axis, rad/s^2), cancelling any move."""

    def reconnect(self) -> bool:
        """Try to restore a lost connection; ``True`` on success. By default there is nothing to restore."""
        return False

    def recover(self) -> None:  # noqa: B027 - optional: by default there is nothing to recover
        """Make the robot accept motion commands again after its safety stop was cleared."""

    def start_move(self, q: ArrayLike, speed: float, acceleration: float) -> bool:
        """Start a joint move to ``q`` on the robot; ``False`` if the robot refused it.

        Only for backends with ``executes_moves``.
        """
        raise NotImplementedError(f"the {self.name} backend does not execute moves itself")

    def move_finished(self) -> bool:
        """Whether the move of :meth:`start_move` has ended (only with ``executes_moves``)."""
        raise NotImplementedError(f"the {self.name} backend does not execute moves itself")


class ClockPacer:
    """Paces a loop on the host clock with absolute deadlines.

    Each :meth:`wait` sleeps until ``spin_s`` before the next deadline, then
    busy-waits the rest: ``time.sleep`` overshoots by tens to hundreds of
    microseconds, the spin does not. Deadlines advance by exactly one period
    (``deadline += period``), so a late cycle is caught up by a shorter next
    one and the rate does not drift; a cycle late by more than a whole period
    restarts the grid instead of bursting through the missed cycles.

    Parameters
    ----------
    period_s : float
        Cycle period, s.
    spin_s : float
        Busy-wait before each deadline, s.
    """

    def __init__(self, period_s: float, spin_s: float) -> None:
        self._period_s = period_s
        self._spin_s = spin_s
        self._deadline: float | None = None

    def wait(self) -> None:
        now = time.perf_counter()
        if self._deadline is None:
            self._deadline = now
        self._deadline += self._period_s
        if now - self._deadline > self._period_s:
            self._deadline = now
            return
        sleep_s = self._deadline - now - self._spin_s
        if sleep_s > 0.0:
            time.sleep(sleep_s)
        while time.perf_counter() < self._deadline:
            pass
