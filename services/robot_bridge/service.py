"""The robot bridge service: the robot loop behind Zenoh.

Threads: the loop runs in the service's run thread (the main thread under
``laif robot-bridge``); Zenoh delivers twists and commands on its own
threads, which only post to the loop's mailbox and command queue; a state
publisher thread encodes and publishes the loop's latest snapshot. Nothing
the loop does waits for the network.

With ``read_only = true`` (a dry run) the backend is opened for reading only
and the loop commands nothing; states carry ``read_only`` and the joint
velocities the loop would have commanded, and the status says so too.
"""

from __future__ import annotations

import gc
import logging
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar

import pinocchio as pin
import zenoh

from laif.common import keys
from laif.common.bus import Bus, RateLimitedLog, TypedPublisher
from laif.common.errors import InvalidMessage
from laif.common.messages import CameraTwistCommand, CommandReply, RobotCommand, RobotState
from laif.common.service import Service
from laif.common.stamps import stamp_problem
from laif.services.robot_bridge.backend import RobotBackend
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings, make_backend
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.loop import RobotLoop, RobotSnapshot
from laif.services.robot_bridge.mailbox import Mailbox

#: ``frame_id`` values accepted for a twist: the base (world) frame, or unset (which means base).
TWIST_FRAMES = ("", "base")
#: How long the publisher thread sleeps between checks for a new snapshot or the end, s.
PUBLISHER_POLL_S = 0.1
#: Longest a thread holding the GIL keeps it while the loop waits for it, s (Python's default, 5 ms,
#: is longer than the loop period).
GIL_SWITCH_INTERVAL_S = 0.0005
#: The bridge is ready once the loop has run this many cycles and a state has been published.
READY_AFTER_CYCLES = 10


def state_message(snapshot: RobotSnapshot) -> RobotState:
    """The :class:`RobotState` of a loop snapshot (frame ``base``)."""
    # Eigen's conversion costs ~2 us against ~25 us for geometry.matrix_to_quat_wxyz: this thread shares
    # the GIL with the loop at 500 Hz. Same convention: unit quaternion with w >= 0.
    x, y, z, w = pin.Quaternion(snapshot.camera_rotation).coeffs().tolist()
    sign = 1.0 if w >= 0.0 else -1.0
    command = None if snapshot.command is None else tuple(snapshot.command.tolist())
    return RobotState.from_fields(
        stamp_ns=snapshot.stamp_ns,
        frame_id="base",
        joint_positions_rad=tuple(snapshot.q.tolist()),
        joint_velocities_rad_s=tuple(snapshot.qdot.tolist()),
        camera_position_m=tuple(snapshot.camera_position.tolist()),
        camera_quat_wxyz=(sign * w, sign * x, sign * y, sign * z),
        mode=snapshot.mode,
        protective_stop=snapshot.safety_stop is not None,
        read_only=snapshot.read_only,
        commanded_joint_velocities_rad_s=command,
    )


class StatePublisher:
    """Publishes the latest loop snapshot from a thread of its own (latest wins; none is queued).

    Parameters
    ----------
    publisher : TypedPublisher
        The robot-state publisher (declared to drop rather than block when congested).
    logger : logging.Logger
    on_published : callable
        Called in the publisher's thread after each state was published (it must return at once).
    """

    def __init__(
        self, publisher: TypedPublisher, logger: logging.Logger, on_published: Callable[[], None] = lambda: None
    ) -> None:
        self.snapshots: Mailbox[RobotSnapshot] = Mailbox()
        self._publisher = publisher
        self._on_published = on_published
        self._warn = RateLimitedLog(logger)
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._publish_until_closed, name="robot-state", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout_s: float = 1.0) -> None:
        """Publish the last snapshot still pending, then end the thread."""
        self._closing.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _publish_until_closed(self) -> None:
        published = 0
        while True:
            letter = self.snapshots.wait_newer(published, PUBLISHER_POLL_S)
            if letter is None:
                if self._closing.is_set():
                    return
                continue
            published = letter.seq
            try:
                self._publisher.put(state_message(letter.value))
            except (InvalidMessage, zenoh.ZError) as exc:
                self._warn.warning("state", f"robot state not published: {exc}")
                continue
            self._on_published()


class RobotBridgeService(Service[RobotBridgeSettings]):
    """Twists and commands in, joint velocities to the robot, robot state out."""

    name: ClassVar[str] = SERVICE_NAME
    settings_model = RobotBridgeSettings
    ready_on_start: ClassVar[bool] = False

    def __init__(self, settings: RobotBridgeSettings, bus: Bus) -> None:
        super().__init__(settings, bus)
        self._warn = RateLimitedLog(self.logger)
        self._loop: RobotLoop | None = None
        self._state_publisher: StatePublisher | None = None
        self._connected = False
        self._jogging_until_s = 0.0  # time.monotonic() until which the operator's jog overrides the viewpoint

    def create_backend(self) -> RobotBackend:
        """The configured robot backend (a subclass may return another, e.g. a fake robot in tests)."""
        return make_backend(self.settings)

    def start(self) -> None:
        settings = self.settings
        self._state_publisher = StatePublisher(
            self.bus.publisher(keys.ROBOT_STATE.key(settings.cell), drop_when_congested=True),
            self.logger,
            self._on_state_published,
        )
        self._loop = RobotLoop(
            self.create_backend(),
            UR5eKinematics((settings.hand_eye.translation_m, settings.hand_eye.quat_wxyz), settings.kinematics.dh()),
            settings.limits,
            settings.loop,
            settings.start_joint_positions_rad,
            self._state_publisher.snapshots.post,
            self.logger,
            read_only=settings.read_only,
        )
        self.bus.subscribe(keys.TWIST.key(settings.cell), CameraTwistCommand, self._on_twist)
        self.bus.subscribe(keys.JOG.key(settings.cell), CameraTwistCommand, self._on_jog)
        self.bus.queryable(keys.ROBOT_COMMAND.key(settings.cell), RobotCommand, self._on_command)
        loop = self._loop
        loop.backend.connect()
        self._connected = True
        self._state_publisher.start()
        self.logger.info(
            "robot backend %s connected%s; kinematics: %s",
            loop.backend.name,
            " READ-ONLY (a dry run: the robot is never commanded)" if settings.read_only else "",
            self._kinematics_description(),
        )

    def run(self, stop: threading.Event) -> None:
        assert self._loop is not None, "run() before start()"
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        # A full collection of everything made at start-up takes ~20 ms with the GIL held (ten loop
        # periods); frozen, later collections only scan what was allocated since.
        gc.collect()
        gc.freeze()
        self._loop.run(stop)

    def shutdown(self) -> None:
        if self._connected and self._loop is not None:
            # The loop commands rest on its own exits; this also covers a start that failed before run().
            self._loop.command_rest()
        if self._state_publisher is not None:
            self._state_publisher.close()
        if self._connected and self._loop is not None:
            self._loop.backend.disconnect()
            self._connected = False

    def status_details(self) -> dict[str, Any]:
        if self._loop is None:
            return {}
        return {**self._loop.status(), "kinematics": self._kinematics_description()}

    def _kinematics_description(self) -> str:
        """``nominal``, or which calibration the kinematics use (its file and identifier)."""
        calibration = self.settings.kinematics.calibration
        if calibration is None:
            return "nominal"
        return f"calibrated {calibration.identifier} ({self.settings.kinematics.calibration_file})"

    def _on_state_published(self) -> None:
        """Publisher thread: the bridge is ready once its loop runs and its states go out."""
        if not self.ready.is_set() and self._loop is not None and self._loop.statistics.cycles >= READY_AFTER_CYCLES:
            self.mark_ready()

    def _stamp_problem(self, stamp_ns: int) -> str | None:
        """Why a message's stamp is not believable on this host's clock, or ``None``."""
        return stamp_problem(stamp_ns, self.settings.loop.max_stamp_offset_s, "loop.max_stamp_offset_s")

    def _on_command(self, command: RobotCommand | None, _selector: object) -> CommandReply:
        """Zenoh's thread: a command with a believable stamp goes to the loop, which answers it."""
        assert command is not None and self._loop is not None
        problem = self._stamp_problem(command.stamp_ns)
        if problem is not None:
            self.bus.counters.add("stale_commands")
            self._warn.warning("command-stamp", f"refused a {command.action} command: {problem}")
            return CommandReply(stamp_ns=time.time_ns(), ok=False, message=f"refused: {problem}")
        return self._loop.execute(command)

    def _on_twist(self, command: CameraTwistCommand) -> None:
        """Zenoh's thread: the viewpoint's twist, unless the operator is jogging (see :meth:`_on_jog`)."""
        if time.monotonic() < self._jogging_until_s:
            self.bus.counters.add("twists_overridden_by_jog")
            return
        self._post_twist(command)

    def _on_jog(self, command: CameraTwistCommand) -> None:
        """Zenoh's thread: the operator's jog twist; while one is fresh (the watchdog's timeout) the viewpoint's
        twists are dropped, so the two never alternate. The same checks and safety chain apply."""
        if self._post_twist(command):
            self._jogging_until_s = time.monotonic() + self.settings.loop.command_timeout_s

    def _post_twist(self, command: CameraTwistCommand) -> bool:
        """Check the frame and the stamp, and hand the twist to the loop; whether it was."""
        if command.frame_id not in TWIST_FRAMES:
            self.bus.counters.add("invalid")
            self._warn.warning(
                "twist-frame", f"dropped a twist in frame {command.frame_id!r}: twists are in the base frame"
            )
            return False
        problem = self._stamp_problem(command.stamp_ns)
        if problem is not None:
            self.bus.counters.add("stale_twists")
            self._warn.warning("twist-stamp", f"dropped a twist from {command.sender}: {problem}")
            return False
        assert self._loop is not None
        self._loop.post_twist(command.linear_m_s + command.angular_rad_s, command.source_stamp_ns)
        return True
