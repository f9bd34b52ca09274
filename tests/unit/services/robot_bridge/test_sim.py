"""The pieces around the robot loop: the simulated UR5e, clock pacing, joint moves, the mailbox, the state (the
safety chain in closed loop under hostile twists and host stalls: tests/integration/bench/test_workspace_limits.py)."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from laif.common.geometry import matrix_to_quat_wxyz, so3_exp
from laif.common.reference import REFERENCE_STARTS
from laif.services.robot_bridge.backend import ClockPacer
from laif.services.robot_bridge.config import LoopSettings, RobotBridgeSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.loop import RobotLoop, RobotSnapshot
from laif.services.robot_bridge.mailbox import Mailbox
from laif.services.robot_bridge.safety import SafetyLimits
from laif.services.robot_bridge.service import state_message
from laif.services.robot_bridge.sim.backend import SimBackend
from laif.services.robot_bridge.sim.config import SimBackendConfig
from laif.services.robot_bridge.trajectory import plan_joint_move
from support.waiting import wait_for

START = np.array(REFERENCE_STARTS[1])
DT = 0.002


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def sim(clock: FakeClock, **config: object) -> SimBackend:
    backend = SimBackend(SimBackendConfig(**config), START, DT, clock=clock)
    backend.connect()
    return backend


def run_cycles(backend: SimBackend, clock: FakeClock, qdot: np.ndarray, acceleration: float, cycles: int) -> None:
    for _ in range(cycles):
        backend.read()
        backend.send_joint_velocity(qdot, acceleration)
        clock.now += DT


def test_sim_accelerates_at_the_speedj_acceleration_then_holds_the_speed() -> None:
    clock = FakeClock()
    backend = sim(clock)
    command = np.array([0.5, -0.25, 0.0, 0.0, 0.0, 0.1])
    run_cycles(backend, clock, command, 2.0, 50)  # 0.1 s: the leading joint reaches 0.2 rad/s
    np.testing.assert_allclose(backend.read().qdot, command * 0.2 / 0.5, atol=1e-9)
    run_cycles(backend, clock, command, 2.0, 200)
    reading = backend.read()
    np.testing.assert_allclose(reading.qdot, command)
    # 0.25 s of ramp (distance 0.0625 rad on the leading joint) then 0.25 s at full speed.
    np.testing.assert_allclose(reading.q - START, command * (0.0625 + 0.125) / 0.5, atol=1e-9)
    assert reading.safety_stop is None


def test_sim_latency_delays_commands_but_not_the_stop() -> None:
    clock = FakeClock()
    backend = sim(clock, latency_cycles=2)
    first, second = np.full(6, 0.1), np.full(6, 0.2)
    backend.send_joint_velocity(first, 10.0)
    backend.send_joint_velocity(second, 10.0)
    np.testing.assert_array_equal(backend.commanded_velocity, 0.0)
    backend.send_joint_velocity(second, 10.0)
    np.testing.assert_array_equal(backend.commanded_velocity, first)
    backend.stop_motion(2.0)
    np.testing.assert_array_equal(backend.commanded_velocity, 0.0)
    backend.send_joint_velocity(first, 10.0)
    np.testing.assert_array_equal(backend.commanded_velocity, 0.0)
    assert backend.stop_count == 1


def test_sim_joint_noise_is_on_the_reading_only_and_reproducible() -> None:
    clock = FakeClock()
    readings = np.array([sim(clock, joint_noise_rad=0.001, seed=3).read().q for _ in range(2)])
    np.testing.assert_array_equal(readings[0], readings[1])
    backend = sim(clock, joint_noise_rad=0.001)
    samples = np.array([backend.read().q for _ in range(2000)])
    np.testing.assert_allclose(samples.mean(axis=0), START, atol=2e-4)
    np.testing.assert_allclose(samples.std(axis=0), 0.001, rtol=0.1)


def test_clock_pacer_never_returns_before_the_deadline() -> None:
    pacer = ClockPacer(DT, spin_s=0.0002)
    start = time.perf_counter()
    for _ in range(20):
        pacer.wait()
    # The grid starts inside the first wait, so after n waits at least n periods have passed.
    assert time.perf_counter() - start >= 20 * DT


@pytest.mark.parametrize(("speed", "acceleration"), [(1.0, 2.0), (0.2, 2.0), (1.0, 0.3)])
def test_joint_move_respects_the_limits_and_starts_and_ends_at_rest(speed: float, acceleration: float) -> None:
    goal = START + np.array([0.5, -0.3, 0.2, 0.0, -0.1, 0.4])
    move = plan_joint_move(START, goal, speed, acceleration)
    t = np.linspace(0.0, move.duration, 2001)
    q, qdot = map(np.array, zip(*(move.sample(ti) for ti in t), strict=True))
    np.testing.assert_allclose(q[0], START)
    np.testing.assert_allclose(q[-1], goal)
    np.testing.assert_allclose(qdot[[0, -1]], 0.0, atol=1e-12)
    assert np.abs(qdot).max() <= speed * (1 + 1e-9)
    assert np.abs(np.diff(qdot, axis=0) / np.diff(t)[:, None]).max() <= acceleration * (1 + 1e-3)
    # The shortest such move: one of the two limits is reached.
    assert np.abs(qdot).max() >= speed * 0.999 or np.abs(np.diff(qdot, axis=0) / np.diff(t)[:, None]).max() >= (
        acceleration * 0.99
    )
    np.testing.assert_allclose(move.sample(move.duration + 1.0)[0], goal)


def test_joint_move_to_where_the_arm_is_takes_no_time() -> None:
    assert plan_joint_move(START, START, 1.0, 2.0).duration == 0.0


def test_mailbox_keeps_only_the_latest_letter_and_wakes_a_waiting_reader() -> None:
    mailbox: Mailbox[int] = Mailbox()
    assert mailbox.latest() is None
    assert mailbox.wait_newer(0, 0.01) is None
    mailbox.post(1)
    mailbox.post(2)
    letter = mailbox.latest()
    assert letter is not None and letter.value == 2 and letter.seq == 2
    assert mailbox.wait_newer(2, 0.01) is None
    threading.Timer(0.05, mailbox.post, args=(3,)).start()
    newer = mailbox.wait_newer(2, 2.0)
    assert newer is not None and newer.value == 3
    mailbox.clear()
    assert mailbox.latest() is None


def test_state_message_quaternion_matches_the_geometry_convention() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        rotation = so3_exp(rng.uniform(-3.0, 3.0, 3))
        snapshot = RobotSnapshot(1, START, np.zeros(6), np.zeros(3), rotation, "idle", None)
        np.testing.assert_allclose(state_message(snapshot).camera_quat_wxyz, matrix_to_quat_wxyz(rotation), atol=1e-12)


def test_the_loop_measures_each_observation_to_the_cycle_applying_its_twist() -> None:
    """Capture to applied, once per source observation: a twist sent again (the viewpoint does at every state)
    or a jog (no source) adds nothing."""
    settings = LoopSettings()
    start = np.array(RobotBridgeSettings().start_joint_positions_rad)
    backend = SimBackend(SimBackendConfig(), tuple(start), settings.period_s)
    loop = RobotLoop(
        backend, UR5eKinematics(), SafetyLimits(), settings, start, lambda _s: None, logging.getLogger("test")
    )
    backend.connect()
    stop = threading.Event()
    runner = threading.Thread(target=loop.run, args=(stop,))
    runner.start()
    try:
        twist = [0.0, 0.0, 0.0, 0.0, 0.0, 0.01]
        captured_ns = time.time_ns() - 40_000_000  # an observation captured 40 ms ago
        for _ in range(3):
            loop.post_twist(twist, captured_ns)
            time.sleep(0.02)
        loop.post_twist(twist)  # no source
        assert wait_for(lambda: loop.statistics.twists_applied >= 1)
        time.sleep(0.05)
        summary = loop.statistics.summary()
        assert loop.statistics.twists_applied == 1
        assert 40.0 <= summary["capture_to_applied_twist_ms_p50"] < 1000.0
    finally:
        stop.set()
        runner.join(5.0)
        backend.disconnect()
