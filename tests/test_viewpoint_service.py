"""The viewpoint service: the control law on live inputs, zero twist when idle or stale, passive mode."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from laif.common import keys
from laif.common.bus import Bus, Selector, ZenohSettings
from laif.common.geometry import look_at_rotation
from laif.common.messages import (
    CameraTwistCommand,
    FingertipObservation,
    Message,
    ModelRecord,
    CommandReply,
    RepetitionCommand,
    RepetitionEvent,
    RobotState,
    ServiceStatus,
)
from laif.common.model import prior_from_record
from laif.common.dmp import DMPConfig
from laif.common.settings import ModelSettings
from laif.common.viewpoint import viewpoint_step
from laif.services.fusion.repetition import train
from laif.services.fusion.store import ModelStore
from laif.services.viewpoint.service import ViewpointService, ViewpointServiceSettings
from laif.common.reference import PIVOT_M
from laif.common.scene import TablePath
from support.bus import alive_tokens, subscribed
from support.camera import ZED2, observation_of
from support.robot import robot_state
from support.services import ServiceThread, laif_process
from support.waiting import holds_throughout, wait_for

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
    settings = ViewpointServiceSettings(cell=CELL, skill="curve", zenoh=client_settings,
                                        passive=getattr(request, "param", False))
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

    def twist_after_state(self, stamp_ns: int | None = None) -> CameraTwistCommand | None:
        while not self.twists.empty():
            self.twists.get()
        self.states.put(state(stamp_ns or time.time_ns()))
        try:
            return self.twists.get(timeout=1.0)
        except queue.Empty:
            return None


def connected(rig: Rig) -> bool:
    return wait_for(lambda: rig.twist_after_state() is not None, 10.0)


def serve_model(bus: Bus, record: ModelRecord) -> None:
    def answer(_request: Message | None, _selector: Selector) -> ModelRecord:
        return record

    bus.queryable(keys.MODEL.key(CELL, skill="curve", repetition=1), None, answer)


def test_twist_follows_the_control_law_and_is_zero_outside_a_repetition(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    record = stored_model()
    serve_model(open_bus(CELL), record)
    rig = Rig(open_bus(CELL))
    assert connected(rig), "the viewpoint service never answered a robot state"
    idle = rig.twist_after_state()
    assert idle.linear_m_s == (0.0, 0.0, 0.0) and idle.angular_rad_s == (0.0, 0.0, 0.0)

    start_ns = time.time_ns()
    rig.events.put(RepetitionEvent(stamp_ns=start_ns, skill="curve", repetition=2, event="started"))
    seen_ns = time.time_ns()
    rig.observations.put(observation(seen_ns))
    deadline = time.monotonic() + 5.0
    twist = None
    while time.monotonic() < deadline:
        twist = rig.twist_after_state()
        if twist is not None and twist.source_stamp_ns == seen_ns:
            break
    assert twist is not None and twist.source_stamp_ns == seen_ns

    # The same tick computed here with the core functions.
    tick = int((twist.stamp_ns - start_ns) / 1e9 / 0.002)
    prior = prior_from_record(record, ModelSettings())
    settings = ViewpointServiceSettings()
    expected = viewpoint_step(prior.covariance(np.array([tick]))[0], ROTATION, POSITION, PIVOT,
                              settings.camera_model, POINT, False, settings.control, ZED2)
    # The state stamp (not the twist stamp) sets the tick; Q varies only slowly, so a nearby tick agrees.
    np.testing.assert_allclose(twist.angular_rad_s, expected.omega, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(twist.linear_m_s, expected.v, rtol=1e-6, atol=1e-7)
    assert np.linalg.norm(twist.angular_rad_s) > 1e-3
    np.testing.assert_allclose(np.cross(twist.angular_rad_s, POSITION - PIVOT), twist.linear_m_s, atol=1e-12)

    # A stale robot state gives a zero twist.
    stale = rig.twist_after_state(time.time_ns() - int(0.5e9))
    assert stale.angular_rad_s == (0.0, 0.0, 0.0)

    rig.events.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="curve", repetition=2, event="stopped"))
    assert wait_until_zero(rig)


def wait_until_zero(rig: Rig) -> bool:
    def zero() -> bool:
        twist = rig.twist_after_state()
        return twist is not None and twist.angular_rad_s == (0.0, 0.0, 0.0)

    return wait_for(zero, 5.0)


def test_stale_observation_gives_zero_twist(viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]) -> None:
    rig = Rig(open_bus(CELL))
    old = time.time_ns() - int(1e9)
    # The camera pose when the observation was captured is known: a state stamped then, before any newer one.
    assert wait_for(lambda: rig.twist_after_state(old) is not None, 10.0)
    rig.events.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="curve", repetition=1, event="started"))
    rig.observations.put(observation(old))

    def judged_stale() -> bool:
        twist = rig.twist_after_state()
        assert twist is not None and twist.source_stamp_ns == 0 and twist.angular_rad_s == (0.0, 0.0, 0.0)
        return _status(rig.bus).counters.get("stale_observation", 0) > 0  # it arrived, and was too old

    assert wait_for(judged_stale, 5.0)


@pytest.mark.parametrize("viewpoint", [True], indirect=True)
def test_passive_mode_publishes_nothing(viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]) -> None:
    rig = Rig(open_bus(CELL))
    assert subscribed(open_bus(CELL).session, keys.TWIST.key(CELL))  # a twist would reach the rig

    def running_on_robot_states() -> bool:
        rig.states.put(state(time.time_ns()))
        return _status_answers(rig.bus) and _status(rig.bus).state == "running"  # ready on its first state

    assert wait_for(running_on_robot_states)
    assert _status(rig.bus).details["passive"] is True

    def no_twist_after_a_state() -> bool:
        rig.states.put(state(time.time_ns()))
        return rig.twists.empty()

    assert holds_throughout(no_twist_after_a_state, 0.5, poll_s=0.02)


def _alive(bus: Bus, service: str) -> bool:
    return bool(alive_tokens(bus.session, keys.ALIVE.key(CELL, service=service)))


def _status(bus: Bus) -> ServiceStatus:
    [status] = bus.query(keys.STATUS.key(CELL, service="viewpoint"), ServiceStatus)
    return status


def test_the_viewpoint_is_ready_only_once_robot_states_flow(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    bus = open_bus(CELL)
    assert wait_for(lambda: _status_answers(bus))
    # Long enough for a token declared at start to have reached this session.
    assert holds_throughout(lambda: not _alive(bus, "viewpoint"), 0.5)
    assert _status(bus).state == "starting"
    rig = Rig(bus)
    assert connected(rig)
    assert wait_for(lambda: _alive(bus, "viewpoint"), 5.0)
    assert _status(bus).state == "running"


def _status_answers(bus: Bus) -> bool:
    try:
        _status(bus)
    except Exception:  # noqa: BLE001 - QueryFailed until the queryable is reachable
        return False
    return True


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
    config.write_text(tomli_w.dumps({"cell": CELL, "skill": "curve", "store_dir": str(tmp_path / "models"),
                                     "hand_lost_timeout_s": 0.0, "end_at_model_duration": False,
                                     "log_level": "WARNING", "zenoh": {"connect": [zenoh_endpoint]}}))
    bus = open_bus(CELL)
    twists: list[tuple[float, CameraTwistCommand]] = []
    bus.subscribe(keys.TWIST.key(CELL), CameraTwistCommand, lambda t: twists.append((time.monotonic(), t)))
    with laif_process("fusion", "--config", str(config), env={**os.environ, "PYTHONUNBUFFERED": "1"}) as fusion, \
            contextlib.closing(Feed(Rig(bus))):
        assert wait_for(lambda: _alive(bus, "fusion") and _alive(bus, "viewpoint"), 30.0)
        assert wait_for(lambda: _status(bus).details["fusion_alive"] is True, 5.0)
        [reply] = bus.query(keys.REPETITION_COMMAND.key(CELL), CommandReply,
                            RepetitionCommand(stamp_ns=time.time_ns(), action="start", skill="curve"))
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


def test_the_twist_is_zero_once_observations_stop_arriving(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    """The arrival-gap timeout, which bounds the motion after a lost link."""
    bus = open_bus(CELL)
    serve_model(bus, stored_model())
    rig = Rig(bus)
    settings = ViewpointServiceSettings(cell=CELL, skill="curve", max_observation_gap_s=0.1, zenoh=client_settings)

    def steering(seconds: float, with_observations: bool) -> list[CameraTwistCommand]:
        """The twists answering robot states at 100 Hz (with an observation each, or none) for ``seconds``."""
        while not rig.twists.empty():
            rig.twists.get()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.time_ns()
            if with_observations:
                rig.observations.put(observation(now))
            rig.states.put(state(now))
            time.sleep(0.01)  # the rate of the states
        twists = []
        while not rig.twists.empty():
            twists.append(rig.twists.get())
        return twists

    with ServiceThread(ViewpointService, settings) as service:
        assert connected(rig)
        rig.events.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="curve", repetition=2, event="started"))
        assert wait_for(lambda: _status(bus).details["steering"] is True)  # repetition 1's model fetched
        fed = steering(0.5, with_observations=True)
        assert any(np.linalg.norm(t.angular_rad_s) > 1e-3 for t in fed[-10:])
        # Observations stop (a cut link); the last one is only 0.15-0.25 s old, younger than max_observation_age_s
        # (0.3 s): the arrival gap, not the age, zeroes the twist.
        starved = steering(0.25, with_observations=False)
        late = [t for t in starved if t.stamp_ns > starved[0].stamp_ns + 150_000_000]
        assert late and all(t.angular_rad_s == (0.0, 0.0, 0.0) for t in late)
        status = _status(bus)
        assert status.counters.get("observation_gap", 0) > 0 and status.details["observation_gap_s"] > 0.1
    assert service.exit_code == 0
