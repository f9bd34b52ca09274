"""Hostile clients of the lab, run as subprocesses on a host (``python -m laif.bench.faults attacks``)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import zenoh

from laif.common import keys
from laif.common.messages import CameraTwistCommand, RobotCommand
from laif.common.reference import REFERENCE_STARTS


def client_config(
    secrets: Path, identity: str | None, endpoint: str, password: bool = True, certificate: bool = True
) -> Any:
    if identity is None:
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("scouting/multicast/enabled", "false")
        if endpoint.startswith("tls/"):
            config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(secrets / "ca.pem")))
    else:
        config = zenoh.Config.from_file(str(secrets / "zenoh" / f"{identity}.json5"))
        if not password:
            config.insert_json5("transport/auth/usrpwd/user", "null")
            config.insert_json5("transport/auth/usrpwd/password", "null")
        if not certificate:
            config.insert_json5("transport/link/tls/connect_certificate", "null")
            config.insert_json5("transport/link/tls/connect_private_key", "null")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "1500")
    return config


def attack(
    secrets: Path,
    identity: str | None,
    endpoint: str,
    cell: str,
    rate_hz: float,
    duration_s: float,
    password: bool = True,
    certificate: bool = True,
    sender: str = "fuzz-attacker",
) -> dict[str, Any]:
    """Publish valid, fast camera twists as ``identity``; returns whether it connected and how many it sent."""
    try:
        session = zenoh.open(client_config(secrets, identity, endpoint, password, certificate))
    except zenoh.ZError as exc:
        return {"connected": False, "sent": 0, "error": str(exc).splitlines()[0][:200]}
    sent = 0
    with session:
        publisher = session.declare_publisher(keys.TWIST.key(cell))
        time.sleep(0.3)
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            twist = CameraTwistCommand(
                stamp_ns=time.time_ns(),
                frame_id="base",
                linear_m_s=(0.0, 0.0, 0.0),
                angular_rad_s=(0.0, 0.0, 0.2),
                sender=sender,
            )
            publisher.put(twist.encode())
            sent += 1
            time.sleep(1.0 / rate_hz)
        # A robot command too: only the operator may send one.
        command = RobotCommand(stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=REFERENCE_STARTS[1])
        replies = list(session.get(keys.ROBOT_COMMAND.key(cell), payload=command.encode(), timeout=0.5))
    return {"connected": True, "sent": sent, "command_replies": sum(r.ok is not None for r in replies)}


def attacks(secrets: Path, clients: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`attack` for each client in turn (one process: the interpreter starts once)."""
    results = []
    for client in clients:
        started_ns = time.time_ns()
        results.append({**attack(secrets, **client), "started_ns": started_ns, "ended_ns": time.time_ns()})
    return results
