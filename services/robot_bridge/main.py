"""``laif robot-bridge --config FILE.toml``: run the robot bridge until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse

from laif.common.service import add_service_arguments as add_arguments
from laif.common.service import service_main
from laif.services.robot_bridge.service import RobotBridgeService

__all__ = ["add_arguments", "main"]


def main(args: argparse.Namespace) -> int:
    return service_main(RobotBridgeService, args)
