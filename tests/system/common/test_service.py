"""The service skeleton as separate processes through the router: typed messages, clean shutdown on SIGTERM and
SIGINT."""

from __future__ import annotations

import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import tomli_w

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import GroundTruthPoint, ServiceStatus
from support.bus import alive_tokens
from support.services import script_process
from support.waiting import wait_for

ECHO = Path(__file__).resolve().parents[2] / "support" / "echo_service.py"


def write_settings(tmp_path: Path, endpoint: str, cell: str = "proc") -> Path:
    path = tmp_path / "echo.toml"
    path.write_text(tomli_w.dumps({"cell": cell, "zenoh": {"mode": "client", "connect": [endpoint]}}))
    return path


def test_two_processes_exchange_typed_messages_and_the_service_stops_on_sigterm(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    with script_process(
        str(ECHO), str(write_settings(tmp_path, zenoh_endpoint)), stderr=subprocess.PIPE, text=True
    ) as process:
        bus = open_bus("proc")
        echoed: list[GroundTruthPoint] = []
        bus.subscribe("laif/proc/test/out", GroundTruthPoint, echoed.append)
        publisher = bus.publisher("laif/proc/test/in")
        point = GroundTruthPoint(stamp_ns=7, frame_id="base", position_m=(0.1, 0.2, 0.3), repetition=1, t_s=0.5)
        assert wait_for(lambda: (publisher.put(point), bool(echoed))[1]), "no echo from the subprocess"
        assert echoed[0] == point

        bus.session.put("laif/proc/test/in", b"\xde\xad")
        [status] = bus.query(keys.STATUS.key("proc", service="echo"), ServiceStatus)
        assert status.service == "echo" and status.state == "running"
        assert wait_for(
            lambda: bus.query(keys.STATUS.key("proc", service="echo"), ServiceStatus)[0].counters.get("invalid", 0) == 1
        )
        assert status.settings["cell"] == "proc"

        process.send_signal(signal.SIGTERM)
        started = time.monotonic()
        code = process.wait(timeout=5.0)
        elapsed = time.monotonic() - started
        assert code == 0
        assert elapsed < 2.0, f"took {elapsed:.2f} s to stop"
        assert alive_tokens(bus.session, keys.ALIVE.pattern("proc"), 1.0) == []


def test_sigint_stops_the_service_too(tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]) -> None:
    with script_process(str(ECHO), str(write_settings(tmp_path, zenoh_endpoint))) as process:
        bus = open_bus("proc")
        key = keys.ALIVE.key("proc", service="echo")
        assert wait_for(lambda: bool(alive_tokens(bus.session, key)))
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=2.0) == 0
