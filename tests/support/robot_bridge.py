"""The robot bridge under test: its client over the bus and the joint speeds of its states."""

from __future__ import annotations

import time

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    RobotCommand,
    RobotState,
    ServiceStatus,
)
from laif.services.robot_bridge.config import SERVICE_NAME
from support.waiting import wait_for

CELL = "robot"
ZERO = (0.0, 0.0, 0.0)


class BridgeClient:
    """The operator's and the viewpoint service's side of a running bridge."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.states: list[RobotState] = []
        bus.subscribe(keys.ROBOT_STATE.key(CELL), RobotState, self.states.append)
        self._twists = bus.publisher(keys.TWIST.key(CELL))

    def twist(self, linear: tuple[float, float, float], angular: tuple[float, float, float] = ZERO) -> int:
        """Publish one twist; returns its stamp (ns)."""
        stamp_ns = time.time_ns()
        self._twists.put(
            CameraTwistCommand(
                stamp_ns=stamp_ns, frame_id="base", linear_m_s=linear, angular_rad_s=angular, sender="test"
            )
        )
        return stamp_ns

    def stream(
        self,
        linear: tuple[float, float, float],
        angular: tuple[float, float, float] = ZERO,
        duration_s: float = 1.0,
        rate_hz: float = 100.0,
    ) -> int:
        """Publish the same twist at ``rate_hz`` for ``duration_s``; returns the last stamp (ns)."""
        end = time.monotonic() + duration_s
        stamp_ns = self.twist(linear, angular)
        while time.monotonic() < end:
            time.sleep(1.0 / rate_hz)  # the stream's rate, as the viewpoint service sends it
            stamp_ns = self.twist(linear, angular)
        return stamp_ns

    def command(self, action: str, **fields: object) -> CommandReply:
        [reply] = self.bus.query(
            keys.ROBOT_COMMAND.key(CELL), CommandReply, RobotCommand(stamp_ns=time.time_ns(), action=action, **fields)
        )
        return reply

    def status(self) -> ServiceStatus:
        [status] = self.bus.query(keys.STATUS.key(CELL, service=SERVICE_NAME), ServiceStatus)
        return status

    def states_since(self, stamp_ns: int) -> list[RobotState]:
        return [state for state in list(self.states) if state.stamp_ns >= stamp_ns]

    def settle(self) -> None:
        """Wait for a state sampled after now: every state sampled before it has arrived."""
        now_ns = time.time_ns()
        assert wait_for(lambda: bool(self.states) and self.states[-1].stamp_ns > now_ns, 5.0), "no new state"


def joint_speeds(state: RobotState) -> float:
    return max(map(abs, state.joint_velocities_rad_s))
