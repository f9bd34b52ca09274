"""``laif robot-bridge --config FILE.toml``: run the robot bridge until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from laif.common.service import configure_logging, load_settings, run_service
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings
from laif.services.robot_bridge.service import RobotBridgeService


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None,
                        help="TOML settings file (see deploy/robot_bridge.toml); LAIF_ROBOT_BRIDGE__* overrides it")


def main(args: argparse.Namespace) -> int:
    settings = load_settings(RobotBridgeSettings, SERVICE_NAME, args.config)
    configure_logging(settings.log_level)
    return run_service(RobotBridgeService, settings)


if __name__ == "__main__":
    entry = argparse.ArgumentParser(prog="python -m laif.services.robot_bridge.main", description=__doc__)
    add_arguments(entry)
    sys.exit(main(entry.parse_args()))
