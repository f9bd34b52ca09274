"""The perception service as a process: it stops cleanly on SIGTERM."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import tomli_w

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import (
    FingertipObservation,
)
from support.bus import alive_tokens
from support.services import laif_process
from support.waiting import wait_for


def test_service_process_stops_cleanly_on_sigterm(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    import signal
    import subprocess

    config = tmp_path / "perception.toml"
    config.write_text(
        tomli_w.dumps(
            {
                "cell": "proc",
                "zenoh": {"connect": [zenoh_endpoint]},
                "source": {
                    "type": "sim",
                    "rate_hz": 50,
                    "trigger": "loop",
                    "static_camera": {"position_m": [0.0, 0.0, 0.5]},
                },
            }
        )
    )
    with laif_process("perception", "--config", str(config), stderr=subprocess.PIPE, text=True) as process:
        bus = open_bus("proc")
        seen: list[FingertipObservation] = []
        bus.subscribe(keys.FINGERTIP.key("proc", camera="cam0"), FingertipObservation, seen.append)
        assert wait_for(lambda: len(seen) > 5), "no observations from the service process"
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=5.0) == 0
        assert alive_tokens(bus.session, keys.ALIVE.pattern("proc"), 1.0) == []
