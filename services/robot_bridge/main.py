"""``laif robot-bridge``: run the robot bridge, or read the arm's factory calibration.

``laif robot-bridge --config FILE.toml`` runs the bridge until SIGINT/SIGTERM.
``laif robot-bridge calibration --host ROBOT [-o FILE]`` reads the UR
controller's kinematic calibration from its primary interface (it sends
nothing to the robot), prints the deltas and the size of the correction, and
writes the file that the bridge's ``[kinematics] calibration_file`` names
(without ``-o``: prints it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from laif.common.service import add_service_arguments, service_main
from laif.services.robot_bridge.calibration import (
    CALIBRATION_LINEARISED,
    CALIBRATION_STATUS_NAMES,
    PRIMARY_PORT,
    PRIMARY_READ_ONLY_PORT,
    KinematicCalibration,
    correction_size,
    read_kinematics_info,
)

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    actions = parser.add_subparsers(
        dest="action", metavar="[calibration]", description="without an action: run the robot bridge"
    )
    calibration = actions.add_parser(
        "calibration",
        help="read the arm's factory kinematic calibration from the UR controller into a file",
        description="Read the UR controller's factory kinematic calibration (the KinematicsInfo of its primary "
        "interface; nothing is sent to the robot) and write it for the bridge's "
        "[kinematics] calibration_file.",
    )
    calibration.add_argument("--host", required=True, help="the robot controller's IP address or host name")
    calibration.add_argument(
        "--port",
        type=int,
        default=PRIMARY_PORT,
        help=f"primary interface port (default {PRIMARY_PORT}; an e-series in local mode "
        f"serves only the read-only one, {PRIMARY_READ_ONLY_PORT})",
    )
    calibration.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for it (default 5)")
    calibration.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        help="calibration file to write (TOML); without it the file is printed",
    )


def main(args: argparse.Namespace) -> int:
    if getattr(args, "action", None) == "calibration":
        return calibration_main(args)
    from laif.services.robot_bridge.service import RobotBridgeService

    return service_main(RobotBridgeService, args)


def calibration_main(args: argparse.Namespace) -> int:
    """Read, report and write the calibration; a :class:`CalibrationError` is the command's error line."""
    source = f"{args.host}:{args.port}"
    info = read_kinematics_info(args.host, args.port, args.timeout)
    calibration = KinematicCalibration.from_kinematics_info(info, source=source)
    report = sys.stderr if args.output is None else sys.stdout
    code = calibration.calibration_status
    status = "not reported" if code is None else CALIBRATION_STATUS_NAMES.get(code, f"{code} (unknown)")
    print(f"kinematic calibration of {source} ({calibration.identifier}; status: {status})", file=report)
    if code != CALIBRATION_LINEARISED:
        print(
            "  note: the controller does not report a linearised factory calibration (URSim reports the nominal table)",
            file=report,
        )
    print("  joint  delta_theta mrad   delta_a mm     delta_d mm   delta_alpha mrad", file=report)
    for joint in range(6):
        print(
            f"  {joint + 1:5d} {calibration.delta_theta_rad[joint] * 1e3:16.4f} "
            f"{calibration.delta_a_m[joint] * 1e3:11.4f} {calibration.delta_d_m[joint] * 1e3:14.4f} "
            f"{calibration.delta_alpha_rad[joint] * 1e3:16.4f}",
            file=report,
        )
    print(
        "  (the shoulder, elbow and wrist-1 axes are nominally parallel: their d and theta deltas can be huge and "
        "cancel)",
        file=report,
    )
    print(f"  against the nominal UR5e, {correction_size(calibration.dh()).summary()}", file=report)
    if args.output is None:
        print(calibration.to_toml(), end="")
        return 0
    calibration.save(args.output)
    print(
        f"written to {args.output}; use it in the robot bridge's settings:\n"
        f'  [kinematics]\n  calibration_file = "{args.output}"',
        file=report,
    )
    return 0
