"""The viewpoint service: the control law on live inputs, zero twist when idle or stale, passive mode, Q at
fusion's estimated phase (the clock without a fresh one), observations without depth."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest

from laif.common import keys
from laif.common.alignment import model_at_phase
from laif.common.bus import Bus, Selector, ZenohSettings
from laif.common.dmp import DMPConfig
from laif.common.messages import (
    CameraTwistCommand,
    FingertipObservation,
    FusionEstimate,
    Message,
    ModelRecord,
    RepetitionEvent,
)
from laif.common.model import prior_from_record
from laif.common.repetition import train
from laif.common.scene import TablePath
from laif.common.settings import ModelSettings
from laif.common.viewpoint import ViewpointResult, ViewpointSettings, viewpoint_step
from laif.services.viewpoint.service import ViewpointService, ViewpointServiceSettings
from support.bus import subscribed
from support.camera import ZED2, observation_of
from support.services import ServiceThread
from support.viewpoint import (
    CELL,
    PIVOT,
    POINT,
    POSITION,
    ROTATION,
    Rig,
    _alive,
    _status,
    observation,
    state,
    stored_model,
)
from support.waiting import holds_throughout, wait_for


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
    expected = viewpoint_step(
        prior.covariance(np.array([tick]))[0],
        ROTATION,
        POSITION,
        PIVOT,
        settings.camera_model,
        POINT,
        False,
        settings.control,
        ZED2,
    )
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


def test_stale_observation_gives_zero_twist(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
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
        assert wait_for(lambda: _status_answers(bus))  # the status queryable is declared after the subscriptions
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


# --- Q at fusion's estimated phase, and observations without depth (issue 14) ---

TICK_S = 0.002


def turning_model() -> ModelRecord:
    """A trained record whose elongated P(t) turns by 90 degrees about z over its 2 s: Q differs along it."""
    t = np.arange(1001) * TICK_S
    estimate = TablePath(duration_s=2.0).position(t)
    theta = 0.5 * np.pi * t / t[-1]
    turn = np.zeros((t.size, 3, 3))
    turn[:, 0, 0], turn[:, 0, 1], turn[:, 1, 0], turn[:, 1, 1] = (
        np.cos(theta),
        -np.sin(theta),
        np.sin(theta),
        np.cos(theta),
    )
    turn[:, 2, 2] = 1.0
    P = turn @ np.diag([4e-2, 1e-4, 1e-4]) @ np.swapaxes(turn, 1, 2)
    return train("curve", 1, 1, t, estimate, P, np.ones(t.size, dtype=bool), DMPConfig())


def fusion_estimate(
    stamp_ns: int,
    repetition: int,
    phase_s: float | None = None,
    phase_std_s: float | None = None,
    phase_rate: float | None = None,
    position: np.ndarray = POINT,
) -> FusionEstimate:
    small = ((1e-4, 0.0, 0.0), (0.0, 1e-4, 0.0), (0.0, 0.0, 1e-4))
    return FusionEstimate(
        stamp_ns=stamp_ns,
        frame_id="base",
        skill="curve",
        repetition=repetition,
        tick=0,
        t_s=0.0,
        position_m=tuple(position),
        covariance_m2=small,
        prediction_m=tuple(position),
        model_covariance_m2=small,
        measurements=1,
        phase_s=phase_s,
        phase_std_s=phase_std_s,
        phase_rate=phase_rate,
    )


def seen(point: np.ndarray, stamp_ns: int, depth: bool = True) -> FingertipObservation:
    """The camera's exact observation of ``point``; without depth as perception reports a depth hole."""
    exact = observation_of(point, POSITION, ROTATION, stamp_ns, seq=1, with_camera_point=depth)
    return exact if depth else exact.model_copy(update={"depth_m": None})


def expected_step(
    Q: np.ndarray,
    point: np.ndarray,
    control: ViewpointSettings = ViewpointSettings(),  # noqa: B008 - a frozen model
) -> ViewpointResult:
    """The control law computed here with the core functions."""
    return viewpoint_step(
        Q, ROTATION, POSITION, PIVOT, ViewpointServiceSettings().camera_model, point, False, control, ZED2
    )


def assert_twist(twist: CameraTwistCommand, expected: ViewpointResult) -> None:
    np.testing.assert_allclose(twist.angular_rad_s, expected.omega, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(twist.linear_m_s, expected.v, rtol=1e-6, atol=1e-9)


def twist_for(
    rig: Rig, observe: Callable[[int], FingertipObservation], before: Callable[[int], None] = lambda _pose_ns: None
) -> tuple[CameraTwistCommand, int]:
    """The twist the service steers by once it has ``observe(stamp)``, and the stamp of the state it was
    computed from.

    A robot state stamped ``pose_ns`` is answered first (the camera pose at capture is then in the service's
    history and the newest state), then ``before(pose_ns)`` runs (e.g. an estimate is published) and the
    observation stamped ``pose_ns`` follows: the service computes the twist when it arrives, from that state,
    and sends it at once.
    """
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        pose_ns = time.time_ns()
        if rig.twist_after_state(pose_ns) is None:
            continue
        before(pose_ns)
        twist = rig.twist_after_observation(observe(pose_ns))
        if twist is not None:
            return twist, pose_ns
    raise AssertionError("the service never steered by the observation")


def publish_estimate(rig: Rig, estimate: FusionEstimate) -> None:
    """Publish a fusion estimate and wait until the service holds it (its status shows its stamp)."""
    rig.estimates.put(estimate)
    assert wait_for(lambda: _status(rig.bus).details["estimate_stamp_ns"] == estimate.stamp_ns, 5.0)


def start_repetition(rig: Rig, repetition: int, start_ns: int) -> None:
    assert connected(rig), "the viewpoint service never answered a robot state"
    assert wait_for(lambda: _status_answers(rig.bus))  # declared after the subscriptions: it may come later
    rig.events.put(RepetitionEvent(stamp_ns=start_ns, skill="curve", repetition=repetition, event="started"))
    assert wait_for(lambda: _status(rig.bus).details["steering"] is True, 10.0)  # the previous model fetched


def test_q_is_the_model_at_the_estimated_phase(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    """A fresh estimate with a phase: Q at its phase, extrapolated at its rate and widened by its spread."""
    record = turning_model()
    serve_model(open_bus(CELL), record)
    rig = Rig(open_bus(CELL))
    start_ns = time.time_ns() - int(1e9)  # the clock says 1 s into the repetition; the phase says 0.3 s
    start_repetition(rig, 2, start_ns)
    phase_s, phase_std_s, phase_rate = 0.3, 0.04, 0.8
    estimate_ns: list[int] = []

    def phased(pose_ns: int) -> None:
        estimate_ns.append(pose_ns - 20_000_000)  # fusion runs behind real time
        publish_estimate(rig, fusion_estimate(estimate_ns[-1], 2, phase_s, phase_std_s, phase_rate))

    twist, state_ns = twist_for(rig, lambda stamp: seen(POINT, stamp), phased)

    # Computed here independently, with the pure functions.
    prior = prior_from_record(record, ModelSettings())
    phase = phase_s + phase_rate * (state_ns - estimate_ns[-1]) / 1e9
    _, [Q] = model_at_phase(prior.x1, prior.Q, np.array([phase]), np.array([phase_std_s]), TICK_S)
    expected = expected_step(Q, POINT)
    assert_twist(twist, expected)
    assert np.linalg.norm(twist.angular_rad_s) > 1e-3
    # Not the clock's Q, nor the phase's without its spread: both would turn the camera otherwise.
    tick = int((state_ns - start_ns) / 1e9 / TICK_S)
    on_clock = expected_step(prior.covariance(np.array([tick]))[0], POINT)
    assert np.linalg.norm(np.subtract(twist.angular_rad_s, on_clock.omega)) > 1e-2
    _, [Q_sharp] = model_at_phase(prior.x1, prior.Q, np.array([phase]), np.array([0.0]), TICK_S)
    assert np.linalg.norm(np.subtract(twist.angular_rad_s, expected_step(Q_sharp, POINT).omega)) > 1e-4
    status = _status(rig.bus)
    assert status.counters.get("steps_on_phase", 0) > 0 and status.details["q_source"] == "phase"


def test_a_stale_or_unphased_estimate_leaves_q_on_the_clock(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    record = turning_model()
    serve_model(open_bus(CELL), record)
    rig = Rig(open_bus(CELL))
    start_ns = time.time_ns() - int(1e9)
    start_repetition(rig, 2, start_ns)
    prior = prior_from_record(record, ModelSettings())

    def on_clock(state_ns: int) -> ViewpointResult:
        tick = int((state_ns - start_ns) / 1e9 / TICK_S)
        return expected_step(prior.covariance(np.array([tick]))[0], POINT)

    max_age_ns = int(viewpoint.max_estimate_age_s * 1e9)
    for estimate in (
        lambda pose_ns: fusion_estimate(pose_ns - max_age_ns - 200_000_000, 2, 0.3, 0.04, 1.0),  # stale
        lambda pose_ns: fusion_estimate(pose_ns, 2),  # fusion does not align: no phase
        lambda pose_ns: fusion_estimate(pose_ns, 3, 0.3, 0.04, 1.0),  # another repetition's
    ):
        twist, state_ns = twist_for(
            rig,
            lambda stamp: seen(POINT, stamp),
            lambda pose_ns, estimate=estimate: publish_estimate(rig, estimate(pose_ns)),
        )
        assert_twist(twist, on_clock(state_ns))
        assert np.linalg.norm(twist.angular_rad_s) > 1e-3
    status = _status(rig.bus)
    assert status.counters.get("steps_on_phase", 0) == 0 and status.counters.get("steps_on_clock", 0) > 0
    assert status.details["q_source"] == "clock"


def test_an_observation_without_depth_steers_at_its_ray(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    """A depth hole: the ray's point closest to the model's prediction at the phase, instead of no twist."""
    record = turning_model()
    serve_model(open_bus(CELL), record)
    rig = Rig(open_bus(CELL))
    start_repetition(rig, 2, time.time_ns() - int(1e9))
    phase_s = 0.8  # a still phase (rate 0): x1 and Q do not depend on the stamps

    def still(pose_ns: int) -> None:
        publish_estimate(rig, fusion_estimate(pose_ns, 2, phase_s, 0.02, 0.0))

    prior = prior_from_record(record, ModelSettings())
    [x1], [Q] = model_at_phase(prior.x1, prior.Q, np.array([phase_s]), np.array([0.02]), TICK_S)

    # The hand where the model predicts it: without its depth the camera steers exactly as with it.
    ray_only, _ = twist_for(rig, lambda stamp: seen(x1, stamp, depth=False), still)
    with_depth, _ = twist_for(rig, lambda stamp: seen(x1, stamp, depth=True), still)
    assert np.linalg.norm(ray_only.angular_rad_s) > 1e-3  # the service used to drop it: a zero twist
    assert_twist(ray_only, expected_step(Q, x1))
    np.testing.assert_allclose(ray_only.angular_rad_s, with_depth.angular_rad_s, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ray_only.linear_m_s, with_depth.linear_m_s, rtol=1e-6, atol=1e-9)

    # The hand 4 cm off the model, across its ray: steered at the ray's point closest to x1 (found here
    # independently), not at the hand's unknown depth.
    ray = (x1 - POSITION) / np.linalg.norm(x1 - POSITION)
    hand = x1 + 0.04 * np.cross(ray, [0.0, 0.0, 1.0]) / np.linalg.norm(np.cross(ray, [0.0, 0.0, 1.0]))
    direction = (hand - POSITION) / np.linalg.norm(hand - POSITION)
    on_ray = POSITION + direction * float(direction @ (x1 - POSITION))
    off_model, _ = twist_for(rig, lambda stamp: seen(hand, stamp, depth=False), still)
    assert_twist(off_model, expected_step(Q, on_ray))
    assert np.linalg.norm(off_model.angular_rad_s) > 1e-3
    status = _status(rig.bus)
    assert status.counters.get("ray_only_observations", 0) >= 2 and status.counters.get("step_errors", 0) == 0


def test_without_a_model_a_ray_is_placed_at_the_fused_estimate_or_the_nominal_depth(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    """Repetition 1 (Q = sigma0^2 I, x1 unknown): the newest fused position, else camera_model.nominal_depth_m.

    With ``Q`` isotropic only the ``full`` gradient (the point's covariance follows the camera) turns the camera.
    """
    control = ViewpointSettings(gradient="full")
    settings = ViewpointServiceSettings(cell=CELL, skill="curve", control=control, zenoh=client_settings)
    rig = Rig(open_bus(CELL))
    Q = ModelSettings().sigma0_m ** 2 * np.eye(3)
    direction = (POINT - POSITION) / np.linalg.norm(POINT - POSITION)
    fused = POINT + np.array([0.0, 0.0, 0.05])  # where fusion has the fingertip
    with ServiceThread(ViewpointService, settings) as service:
        start_repetition(rig, 1, time.time_ns())
        # No estimate yet: at the nominal depth along the optical axis.
        nominal, _ = twist_for(rig, lambda stamp: seen(POINT, stamp, depth=False))
        nominal_point = POSITION + direction * settings.camera_model.nominal_depth_m / float(
            (ROTATION.T @ direction)[2]
        )
        assert_twist(nominal, expected_step(Q, nominal_point, control))
        assert np.linalg.norm(nominal.angular_rad_s) > 1e-4
        # A fresh fused estimate: at the ray's point closest to it.
        near_fused, _ = twist_for(
            rig,
            lambda stamp: seen(POINT, stamp, depth=False),
            lambda pose_ns: publish_estimate(rig, fusion_estimate(pose_ns, 1, position=fused)),
        )
        on_ray = POSITION + direction * float(direction @ (fused - POSITION))
        assert_twist(near_fused, expected_step(Q, on_ray, control))
        assert np.linalg.norm(np.subtract(near_fused.angular_rad_s, nominal.angular_rad_s)) > 1e-4
        status = _status(rig.bus)
        assert status.counters.get("steps_first_repetition", 0) > 0 and status.details["q_source"] == "first_repetition"
    assert service.exit_code == 0


def test_an_observation_stamped_in_the_future_is_refused_and_counted(
    viewpoint: ViewpointServiceSettings, open_bus: Callable[[str], Bus]
) -> None:
    """As the robot bridge refuses commands (one check, laif.common.stamps): it never becomes the target."""
    serve_model(open_bus(CELL), stored_model())
    rig = Rig(open_bus(CELL))
    assert connected(rig)
    rig.events.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="curve", repetition=2, event="started"))
    future_ns = time.time_ns() + int(5e9)  # beyond max_future_stamp_s = 0.5
    rig.observations.put(observation(future_ns))
    assert wait_for(lambda: _status(rig.bus).counters.get("future_observations", 0) == 1)
    # The next believable observation (its camera pose known) is what the service steers by.
    twist, seen_ns = twist_for(rig, observation)
    assert twist.source_stamp_ns == seen_ns != future_ns
    assert _status(rig.bus).counters["future_observations"] == 1
