"""Readiness of the robot loop without a bus: a command that arrives before the loop runs waits for it."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from laif.common.messages import CommandReply, RobotCommand
from laif.services.robot_bridge.config import LoopSettings, RobotBridgeSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.loop import RobotLoop
from laif.services.robot_bridge.safety import SafetyLimits
from laif.services.robot_bridge.sim.backend import SimBackend
from laif.services.robot_bridge.sim.config import SimBackendConfig
from support.waiting import holds_throughout


def test_a_command_that_arrives_before_the_loop_runs_waits_for_it() -> None:
    loop_settings = LoopSettings()
    start = np.array(RobotBridgeSettings().start_joint_positions_rad)
    backend = SimBackend(SimBackendConfig(), tuple(start), loop_settings.period_s)
    loop = RobotLoop(
        backend, UR5eKinematics(), SafetyLimits(), loop_settings, start, lambda _s: None, logging.getLogger("test")
    )
    backend.connect()
    replies: list[CommandReply] = []
    caller = threading.Thread(
        target=lambda: replies.append(loop.execute(RobotCommand(stamp_ns=time.time_ns(), action="stop"), 2.0))
    )
    caller.start()
    assert holds_throughout(lambda: caller.is_alive() and not replies, 0.3)  # it waits, not refused at once
    stop = threading.Event()
    runner = threading.Thread(target=loop.run, args=(stop,))
    runner.start()
    caller.join(3.0)
    stop.set()
    runner.join(5.0)
    backend.disconnect()
    assert replies and replies[0].ok, replies
    # Once the loop has ended, a command is refused at once.
    began = time.monotonic()
    late = loop.execute(RobotCommand(stamp_ns=time.time_ns(), action="stop"), 2.0)
    assert not late.ok and "not running" in late.message and time.monotonic() - began < 0.5
