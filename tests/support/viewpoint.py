"""The viewpoint service under test: its rig of stored model, robot states and observations over a router."""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.dmp import DMPConfig
from laif.common.geometry import look_at_rotation
from laif.common.messages import (
    CameraTwistCommand,
    FingertipObservation,
    ModelRecord,
    RobotState,
    ServiceStatus,
)
from laif.common.reference import PIVOT_M
from laif.common.repetition import train
from laif.common.scene import TablePath
from laif.services.viewpoint.service import ViewpointService, ViewpointServiceSettings
from support.bus import alive_tokens
from support.camera import observation_of
from support.robot import robot_state
from support.services import ServiceThread

CELL = "vptest"
PIVOT = np.array(PIVOT_M)
POSITION = PIVOT + np.array([-0.3, -0.25, 0.4])
ROTATION = look_at_rotation(POSITION, PIVOT)
POINT = PIVOT + np.array([0.03, 0.01, 0.01])


def stored_model() -> ModelRecord:
    """A real trained record whose P(t) is elongated, so the gradient is far from zero."""
    t = np.arange(1001) * 0.002
    estimate = TablePath(duration_s=2.0).position(t)
    P = np.broadcast_to(np.diag([4e-2, 1e-4, 1e-4]), (t.size, 3, 3)).copy()
    return train("curve", 1, 1, t, estimate, P, np.ones(t.size, dtype=bool), DMPConfig())


@pytest.fixture()
def viewpoint(client_settings: ZenohSettings, request: pytest.FixtureRequest) -> Iterator[ViewpointServiceSettings]:
    settings = ViewpointServiceSettings(
        cell=CELL, skill="curve", zenoh=client_settings, passive=getattr(request, "param", False)
    )
    service = ServiceThread(ViewpointService, settings)
    yield settings
    assert service.stop() == 0


def state(stamp_ns: int) -> RobotState:
    return robot_state(stamp_ns, POSITION, ROTATION)


def observation(stamp_ns: int) -> FingertipObservation:
    return observation_of(POINT, POSITION, ROTATION, stamp_ns, seq=1, with_camera_point=True)


class Rig:
    """Publishers into the viewpoint service and the twists it sends back."""

    def __init__(self, bus: Bus) -> None:
        self.bus = bus
        self.twists: queue.Queue[CameraTwistCommand] = queue.Queue()
        bus.subscribe(keys.TWIST.key(CELL), CameraTwistCommand, self.twists.put)
        self.states = bus.publisher(keys.ROBOT_STATE.key(CELL))
        self.observations = bus.publisher(keys.FINGERTIP.key(CELL, camera="camera"))
        self.events = bus.publisher(keys.REPETITION_EVENT.key(CELL))
        self.estimates = bus.publisher(keys.ESTIMATE.key(CELL))

    def twist_after_state(self, stamp_ns: int | None = None) -> CameraTwistCommand | None:
        while not self.twists.empty():
            self.twists.get()
        self.states.put(state(stamp_ns or time.time_ns()))
        try:
            return self.twists.get(timeout=1.0)
        except queue.Empty:
            return None

    def twist_after_observation(self, observation: FingertipObservation) -> CameraTwistCommand | None:
        """The twist the service sends when ``observation`` arrives, before any further robot state."""
        while not self.twists.empty():
            self.twists.get()
        self.observations.put(observation)
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                twist = self.twists.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                return None
            if twist.source_stamp_ns == observation.stamp_ns:
                return twist
        return None


def _alive(bus: Bus, service: str) -> bool:
    return bool(alive_tokens(bus.session, keys.ALIVE.key(CELL, service=service)))


def _status(bus: Bus) -> ServiceStatus:
    [status] = bus.query(keys.STATUS.key(CELL, service="viewpoint"), ServiceStatus)
    return status
