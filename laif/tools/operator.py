"""``laif operator ACTION``: the operator's console of a cell, built on the one operator client.

    laif operator status [--json]          every service's readiness, state, counters, clock offsets; the
                                           robot's joints, mode and the limits in force
    laif operator move-to START|q1..q6     a reference start configuration (1, 2, 3), the bridge's own
                                           (``start``) or six joint angles in rad; asks first on a real
                                           robot (``--yes`` skips)
    laif operator start|stop|abort         a repetition of the fusion service's skill
    laif operator stop-robot|resume        stop the robot (it refuses motion until resumed) / resume
    laif operator jog                      an interactive jog of the camera (see laif.tools.jog)

The connection options are :mod:`laif.deployment.connection`'s (``--map``, ``--cell``,
``--connect``, ``--zenoh-config``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from laif.client.operator import FUSION, ROBOT_BRIDGE, OperatorClient, OperatorError
from laif.common import keys
from laif.common.bus import Bus, open_session
from laif.common.errors import LaifError
from laif.common.reference import REFERENCE_STARTS
from laif.deployment import connection

ACTIONS = ("status", "move-to", "start", "stop", "abort", "stop-robot", "resume", "jog")
DEFAULT_CELL = "sim"
STATE_WAIT_S = 1.0  # for the robot's first state after connecting


class ConsoleError(LaifError):
    """A console request that cannot be carried out (a bad target, a refused confirmation)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=ACTIONS)
    parser.add_argument("target", nargs="*", help="move-to: 1, 2, 3 (a reference start), start, or q1 .. q6 (rad)")
    parser.add_argument("--skill", default=None, help="start/stop/abort: the skill (default: the fusion service's)")
    parser.add_argument("--yes", action="store_true", help="move-to: do not ask before moving a real robot")
    parser.add_argument(
        "--speed", type=float, default=None, help="move-to: speed scale (0, 1]; jog: linear speed, m/s (default 0.02)"
    )
    parser.add_argument("--json", action="store_true", help="status: print one JSON object")
    connection.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    joined = connection.resolve(args)
    cell = joined.cell or DEFAULT_CELL
    with open_session(joined.zenoh) as session, Bus(session, cell) as bus:
        client = OperatorClient(bus, args.skill or "default")
        if args.action == "status":
            report = status_report(client)
            print(json.dumps(report, indent=2) if args.json else format_status(report))
            return 0
        if args.action == "move-to":
            return move_to(client, args.target, args.yes, 1.0 if args.speed is None else args.speed)
        if args.action in ("start", "stop", "abort"):
            if args.skill is None:
                client.skill = str(client.status(FUSION).details.get("skill", "default"))
            reply = {
                "start": client.start_repetition,
                "stop": client.stop_repetition,
                "abort": client.abort_repetition,
            }[args.action]()
            print(f"{reply.message} (skill {client.skill})")
            return 0
        if args.action in ("stop-robot", "resume"):
            reply = client.stop_robot() if args.action == "stop-robot" else client.resume()
            print(reply.message)
            return 0
        from laif.tools.jog import jog

        return jog(client, 0.02 if args.speed is None else args.speed)


def joint_target(target: list[str]) -> tuple[float, ...] | None:
    """The joints a ``move-to`` target names: None for the bridge's own start configuration."""
    if target == ["start"]:
        return None
    if len(target) == 1 and target[0] in {str(i) for i in range(1, len(REFERENCE_STARTS) + 1)}:
        return REFERENCE_STARTS[int(target[0]) - 1]
    if len(target) == 6:
        try:
            return tuple(float(q) for q in target)
        except ValueError:
            pass
    raise ConsoleError(
        f"move-to {' '.join(target) or '(nothing)'}: say 1, 2 or 3 (a reference start "
        "configuration), start (the bridge's own) or six joint angles in rad"
    )


def move_to(client: OperatorClient, target: list[str], yes: bool, speed_scale: float) -> int:
    joints = joint_target(target)
    where = "its start configuration" if joints is None else "(" + ", ".join(f"{q:.4f}" for q in joints) + ") rad"
    confirm_motion(
        client,
        yes,
        "confirm the move interactively",
        f"to {where} at speed scale {speed_scale:g}? Keep the workspace clear.",
        "move-to",
    )
    client.move_to(joints, speed_scale=speed_scale)
    print(f"at {where}")
    return 0


def confirm_motion(client: OperatorClient, yes: bool, how: str, question: str, what: str) -> None:
    """On a real robot (not the sim backend), ask before moving it, unless ``yes``; refuse without a terminal.

    ``question`` follows "Move the <backend> robot ..."; ``how`` says what to do without a terminal.
    """
    backend = str(client.status(ROBOT_BRIDGE).settings.get("backend", {}).get("type", "?"))
    if backend == "sim" or yes:
        return
    if not sys.stdin.isatty():
        raise ConsoleError(f"the robot ({backend}) is real: {how}, or pass --yes")
    answer = input(f"Move the {backend} robot {question} [y/N] ")
    if answer.strip().lower() not in ("y", "yes"):
        raise ConsoleError(f"{what}: not confirmed; the robot did not move")


def status_report(client: OperatorClient) -> dict[str, Any]:
    """What ``status`` shows, as one JSON-able object."""
    alive = client.alive()
    try:
        statuses = client.statuses()
    except OperatorError:
        statuses = {}
    services: dict[str, Any] = {}
    for name in sorted(alive | set(statuses)):
        status = statuses.get(name)
        services[name] = {"ready": name in alive} | (
            {}
            if status is None
            else {
                "state": status.state,
                "version": status.version,
                "uptime_s": round(status.uptime_s, 1),
                "counters": {k: v for k, v in sorted(status.counters.items()) if v},
                "details": status.details,
            }
        )
    robot: dict[str, Any] = {}
    deadline = time.monotonic() + STATE_WAIT_S
    while (state := client.latest_state()) is None and ROBOT_BRIDGE in alive and time.monotonic() < deadline:
        time.sleep(0.01)
    if state is not None:
        robot = {
            "mode": state.mode,
            "joints_rad": list(state.joint_positions_rad),
            "camera_position_m": list(state.camera_position_m),
        }
    bridge = statuses.get(ROBOT_BRIDGE)
    if bridge is not None:
        robot["backend"] = bridge.settings.get("backend", {}).get("type")
        robot["limits"] = bridge.settings.get("limits", {})
    fusion = statuses.get(FUSION)
    clock = {} if fusion is None else fusion.details.get("clock_offsets", {})
    return {
        "cell": client.cell,
        "services": services,
        "robot": robot,
        "clock_offsets": clock,
        "alive_key": keys.ALIVE.pattern(client.cell),
    }


def format_status(report: dict[str, Any]) -> str:
    lines = [f"cell {report['cell']}"]
    if not report["services"]:
        lines.append(
            f"  no service answers (liveliness {report['alive_key']}): is the router reachable and the cell right?"
        )
    for name, service in report["services"].items():
        head = f"  {name:14s} {'ready' if service['ready'] else 'NOT READY':9s} {service.get('state', '-'):9s}"
        if "uptime_s" in service:
            head += f" up {service['uptime_s']:.0f} s"
        lines.append(head)
        counters = service.get("counters", {})
        if counters:
            lines.append("      " + ", ".join(f"{k} {v}" for k, v in counters.items()))
        scalars = {k: v for k, v in service.get("details", {}).items() if isinstance(v, (int, float, str, bool))}
        if scalars:
            lines.append(
                "      " + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in scalars.items())
            )
    robot = report["robot"]
    if robot:
        lines.append(f"  robot: {robot.get('backend', '?')} backend, mode {robot.get('mode', '?')}")
        if "joints_rad" in robot:
            lines.append("      joints (rad) " + " ".join(f"{q:+.4f}" for q in robot["joints_rad"]))
        if robot.get("limits"):
            lines.append("      limits " + ", ".join(f"{k} {v}" for k, v in robot["limits"].items()))
    for service, offset in report["clock_offsets"].items():
        lines.append(f"  clock offset of {service}: {offset}")
    return "\n".join(lines)
