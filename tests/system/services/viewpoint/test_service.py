"""The viewpoint service with fusion as a process: the camera stops as soon as the fusion service dies."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import tomli_w

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    RepetitionCommand,
)
from laif.services.fusion.store import ModelStore
from laif.services.viewpoint.service import ViewpointServiceSettings
from support.services import laif_process
from support.viewpoint import (
    CELL,
    Rig,
    _alive,
    _status,
    observation,
    state,
    stored_model,
)
from support.waiting import holds_throughout, wait_for


class Feed:
    """Robot states every 5 ms and observations every 20 ms, stamped now, from a background thread."""

    def __init__(self, rig: Rig) -> None:
        self.rig = rig
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        k = 0
        while not self.stop.wait(0.005):
            now = time.time_ns()
            self.rig.states.put(state(now))
            if k % 4 == 0:
                self.rig.observations.put(observation(now))
            k += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5.0)


def _steering(twists: list[tuple[float, CameraTwistCommand]]) -> bool:
    return bool(twists) and np.linalg.norm(twists[-1][1].angular_rad_s) > 1e-3


def test_the_camera_stops_as_soon_as_the_fusion_service_dies(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus], tmp_path: Path, zenoh_endpoint: str
) -> None:
    """A real fusion process, killed with SIGKILL mid-repetition: no event says so, its liveliness token does."""
    ModelStore(tmp_path / "models").save(stored_model())  # repetition 2 steers with a real, elongated Q(t)
    config = tmp_path / "fusion.toml"
    config.write_text(
        tomli_w.dumps(
            {
                "cell": CELL,
                "skill": "curve",
                "store_dir": str(tmp_path / "models"),
                "end": {"hand_lost_s": 0.0, "at_model_duration": False, "on_data": False},
                "log_level": "WARNING",
                "zenoh": {"connect": [zenoh_endpoint]},
            }
        )
    )
    bus = open_bus(CELL)
    twists: list[tuple[float, CameraTwistCommand]] = []
    bus.subscribe(keys.TWIST.key(CELL), CameraTwistCommand, lambda t: twists.append((time.monotonic(), t)))
    with (
        laif_process("fusion", "--config", str(config), env={**os.environ, "PYTHONUNBUFFERED": "1"}) as fusion,
        contextlib.closing(Feed(Rig(bus))),
    ):
        assert wait_for(lambda: _alive(bus, "fusion") and _alive(bus, "viewpoint"), 30.0)
        assert wait_for(lambda: _status(bus).details["fusion_alive"] is True, 5.0)
        [reply] = bus.query(
            keys.REPETITION_COMMAND.key(CELL),
            CommandReply,
            RepetitionCommand(stamp_ns=time.time_ns(), action="start", skill="curve"),
        )
        assert reply.ok and reply.message == "started repetition 2", reply.message
        assert wait_for(lambda: _steering(twists), 10.0), "the viewpoint never steered"

        killed = time.monotonic()
        fusion.send_signal(signal.SIGKILL)
        assert fusion.wait(timeout=10.0) == -signal.SIGKILL
        assert wait_for(lambda: any(at > killed and t.angular_rad_s == (0.0, 0.0, 0.0) for at, t in twists), 5.0)
        stopped = min(at for at, t in twists if at > killed and t.angular_rad_s == (0.0, 0.0, 0.0))
        assert stopped - killed < 0.5, f"the camera stopped {stopped - killed:.2f} s after fusion died"

        def still_after_stopping() -> bool:
            after = [t for at, t in twists if at > stopped]
            return all(t.angular_rad_s == (0.0, 0.0, 0.0) and t.linear_m_s == (0.0, 0.0, 0.0) for t in after)

        assert wait_for(lambda: any(at > stopped for at, _ in twists), 5.0)
        assert holds_throughout(still_after_stopping, 0.3)  # and it stays still
        status = _status(bus)
        assert status.details["fusion_alive"] is False and status.details["steering"] is False
        assert status.counters["fusion_lost"] == 1
