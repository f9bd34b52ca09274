"""The robot bridge with the simulated UR5e, end to end through an in-process Zenoh router.

Each test runs the service in a thread (one test runs it as a subprocess),
drives it like the viewpoint service and the operator would (twists on the
twist key, commands through the command queryable) and judges it only by
what it publishes: robot states and its status. One test runs the dry run
(``read_only``): the states carry the joint velocities it would command.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.geometry import quat_wxyz_to_matrix, so3_log
from laif.common.messages import CameraTwistCommand, CommandReply, RobotCommand, RobotState
from laif.common.reference import REFERENCE_STARTS
from laif.services.robot_bridge.calibration import KinematicCalibration
from laif.services.robot_bridge.config import LoopSettings, RobotBridgeSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.safety import SafetyLimits, limit_command
from laif.services.robot_bridge.service import RobotBridgeService
from support.robot_bridge import CELL, ZERO, BridgeClient, joint_speeds
from support.services import ServiceThread
from support.waiting import holds_throughout, wait_for

LIMITS = SafetyLimits()
TIMEOUT_S = 0.1


@pytest.fixture()
def start_bridge(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> Iterator[Callable[..., BridgeClient]]:
    """Factory: run a sim-backed bridge in a thread with the given settings; stopped at teardown."""
    running: list[ServiceThread] = []

    def start(**overrides: object) -> BridgeClient:
        settings = RobotBridgeSettings(cell=CELL, zenoh=client_settings, **overrides)
        running.append(ServiceThread(RobotBridgeService, settings))
        client = BridgeClient(open_bus(CELL))
        assert wait_for(lambda: bool(client.states), 10.0), "the bridge published no state"
        return client

    yield start
    for service in running:
        assert service.stop() == 0, "the bridge did not stop cleanly"


def camera_twist_between(a: RobotState, b: RobotState) -> tuple[np.ndarray, np.ndarray]:
    """Mean linear and angular (world) velocity of the camera from state ``a`` to state ``b``."""
    dt = (b.stamp_ns - a.stamp_ns) * 1e-9
    linear = (np.array(b.camera_position_m) - np.array(a.camera_position_m)) / dt
    rotation_a, rotation_b = quat_wxyz_to_matrix(a.camera_quat_wxyz), quat_wxyz_to_matrix(b.camera_quat_wxyz)
    return linear, so3_log(rotation_b @ rotation_a.T) / dt


def test_a_twist_stream_moves_the_camera_with_the_commanded_twist(start_bridge: Callable[..., BridgeClient]) -> None:
    # A generous watchdog: a stall of this test's twist stream on a busy machine must not end the motion.
    bridge = start_bridge(start_joint_positions_rad=REFERENCE_STARTS[1], loop=LoopSettings(command_timeout_s=0.5))
    linear, angular = (0.03, -0.02, 0.02), (0.05, -0.05, 0.1)
    started_ns = time.time_ns()
    bridge.stream(linear, angular, duration_s=1.0)
    bridge.settle()
    # Skip the first 0.3 s: the acceleration limit ramps the joints up.
    window = [s for s in bridge.states_since(started_ns + 300_000_000) if s.mode == "running"]
    assert len(window) > 100
    measured_linear, measured_angular = camera_twist_between(window[0], window[-1])
    np.testing.assert_allclose(measured_linear, linear, atol=0.002)
    np.testing.assert_allclose(measured_angular, angular, atol=0.005)
    active = bridge.status().details["active_limits"]
    assert {name: count for name, count in active.items() if count and name != "joint_acceleration"} == {}


def test_stopping_the_stream_brings_every_joint_to_rest_within_the_timeout(
    start_bridge: Callable[..., BridgeClient],
) -> None:
    bridge = start_bridge(start_joint_positions_rad=REFERENCE_STARTS[1])
    last_twist_ns = bridge.stream((0.02, 0.01, 0.01), (0.0, 0.0, 0.05), duration_s=0.5)
    assert joint_speeds(bridge.states[-1]) > 0.0
    assert wait_for(lambda: bridge.states[-1].mode == "idle" and joint_speeds(bridge.states[-1]) == 0.0, 5.0)
    bridge.settle()
    after = bridge.states_since(last_twist_ns)
    at_rest = [s for s in after if joint_speeds(s) == 0.0]
    assert at_rest, "the joints did not come to rest"
    first_rest = at_rest[0]
    assert first_rest.stamp_ns - last_twist_ns <= (TIMEOUT_S + 0.1) * 1e9
    assert all(joint_speeds(s) == 0.0 for s in after if s.stamp_ns >= first_rest.stamp_ns)
    assert bridge.states[-1].mode == "idle"
    assert bridge.status().details["watchdog_trips"] >= 1


def test_invalid_or_nan_twists_never_reach_the_robot(start_bridge: Callable[..., BridgeClient]) -> None:
    bridge = start_bridge()
    valid = CameraTwistCommand(stamp_ns=1, linear_m_s=(0.05, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.25)).encode()
    bad_payloads = [
        valid.replace(b"0.05", b"NaN"),
        valid.replace(b"0.25", b"Infinity"),
        valid.replace(b"[0.05,0.0,0.0]", b"[0.05,0.0]"),
        valid.replace(b"0.05", b'"fast"'),
        valid.replace(b'"frame_id":""', b'"frame_id":"camera"'),
        b"\xde\xad\xbe\xef",
        b"",
    ]
    assert all(payload != valid for payload in bad_payloads)
    start_q = bridge.states[-1].joint_positions_rad
    for payload in bad_payloads * 3:
        bridge.bus.session.put(keys.TWIST.key(CELL), payload, congestion_control=zenoh.CongestionControl.BLOCK)
    expected = 3 * len(bad_payloads)
    assert wait_for(lambda: bridge.status().counters.get("invalid", 0) == expected), bridge.status().counters
    bridge.settle()
    assert all(joint_speeds(s) == 0.0 for s in bridge.states)
    assert bridge.states[-1].joint_positions_rad == start_q
    assert bridge.states[-1].mode == "idle"


def test_a_twist_towards_the_floor_stops_at_the_minimum_camera_height(
    start_bridge: Callable[..., BridgeClient],
) -> None:
    bridge = start_bridge()  # rep-1 start: the camera is 0.224 m above the base plane
    assert bridge.states[-1].camera_position_m[2] > LIMITS.min_camera_height_m + 0.02
    started_ns = time.time_ns()
    bridge.stream((0.02, 0.0, -0.06), duration_s=1.2)
    bridge.settle()
    states = bridge.states_since(started_ns)
    heights = [s.camera_position_m[2] for s in states]
    # The final workspace cut reaches the arm through speedJ's acceleration: a sub-millimetre dip.
    assert min(heights) >= LIMITS.min_camera_height_m - 0.001
    assert heights[-1] < LIMITS.min_camera_height_m + 0.002, "the camera never reached the floor"
    tail = [s for s in states if s.stamp_ns >= states[-1].stamp_ns - 300_000_000]
    linear, _ = camera_twist_between(tail[0], tail[-1])
    assert abs(linear[2]) < 0.001, "the downward motion did not stop"
    assert bridge.status().details["active_limits"]["workspace"] > 0


def test_the_stop_command_wins_over_a_twist_stream_until_resume(start_bridge: Callable[..., BridgeClient]) -> None:
    bridge = start_bridge(start_joint_positions_rad=REFERENCE_STARTS[1])
    streaming = threading.Event()
    streaming.set()

    def keep_streaming() -> None:
        while streaming.is_set():
            bridge.twist((0.02, 0.0, 0.02))
            time.sleep(0.01)  # a 100 Hz stream

    streamer = threading.Thread(target=keep_streaming)
    streamer.start()
    try:
        assert wait_for(lambda: joint_speeds(bridge.states[-1]) > 0.0)
        reply = bridge.command("stop")
        assert reply.ok, reply.message
        stopped_ns = time.time_ns()
        assert wait_for(lambda: bool(after := bridge.states_since(stopped_ns)) and joint_speeds(after[-1]) == 0.0)
        # The twists keep coming: the stop must hold against them.
        assert holds_throughout(
            lambda: (
                all(s.mode == "stopped" for s in bridge.states_since(stopped_ns))
                and joint_speeds(bridge.states[-1]) == 0.0
            ),
            0.3,
        )
        refused = bridge.command("move_to", joint_positions_rad=REFERENCE_STARTS[0])
        assert not refused.ok and "resume" in refused.message
        assert bridge.command("resume").ok
        assert wait_for(lambda: bridge.states[-1].mode == "running" and joint_speeds(bridge.states[-1]) > 0.0)
    finally:
        streaming.clear()
        streamer.join()


def test_move_to_reaches_the_target_and_refuses_targets_outside_the_limits(
    start_bridge: Callable[..., BridgeClient],
) -> None:
    bridge = start_bridge()
    target = REFERENCE_STARTS[1]
    reply = bridge.command("move_to", joint_positions_rad=target)
    assert reply.ok, reply.message
    assert wait_for(lambda: bridge.states[-1].mode == "moving", 1.0)
    assert wait_for(lambda: bridge.states[-1].mode != "moving", 5.0)
    final = bridge.states[-1]
    assert final.mode == "idle"
    np.testing.assert_allclose(final.joint_positions_rad, target, atol=1e-3)
    assert max(joint_speeds(s) for s in bridge.states) <= LIMITS.joint_speed_rad_s + 1e-9

    beyond = list(target)
    beyond[2] = LIMITS.joint_upper_rad[2] - LIMITS.joint_position_margin_rad / 2
    refused = bridge.command("move_to", joint_positions_rad=tuple(beyond))
    assert not refused.ok and "joint limits" in refused.message
    # Rep 1 with the shoulder lowered by 0.3 rad: the camera would be 0.11 m above the base plane.
    low = (0.0205, -1.7097, -2.2172, -1.0383, 2.2139, -1.2630)
    refused = bridge.command("move_to", joint_positions_rad=low)
    assert not refused.ok and "workspace" in refused.message, refused.message
    bridge.settle()
    np.testing.assert_allclose(bridge.states[-1].joint_positions_rad, target, atol=1e-3)


@pytest.mark.parametrize(
    "stamp_ns", [1, time.time_ns() + 100 * 365 * 86400 * 10**9, 2**63 - 1], ids=["1970", "in-100-years", "int64-max"]
)
def test_twists_and_commands_with_unbelievable_stamps_are_refused_and_counted(
    start_bridge: Callable[..., BridgeClient], stamp_ns: int
) -> None:
    bridge = start_bridge()
    start_q = bridge.states[-1].joint_positions_rad
    twist = CameraTwistCommand(
        stamp_ns=stamp_ns, frame_id="base", linear_m_s=(0.05, 0.0, 0.0), angular_rad_s=ZERO, sender="test"
    )
    publisher = bridge.bus.publisher(keys.TWIST.key(CELL))
    for _ in range(30):
        publisher.put(twist)
    assert wait_for(lambda: bridge.status().counters.get("stale_twists", 0) == 30), bridge.status().counters
    bridge.settle()
    assert all(joint_speeds(s) == 0.0 for s in bridge.states)
    assert bridge.states[-1].joint_positions_rad == start_q
    [reply] = bridge.bus.query(
        keys.ROBOT_COMMAND.key(CELL), CommandReply, RobotCommand(stamp_ns=stamp_ns, action="move_to")
    )
    assert not reply.ok and "loop.max_stamp_offset_s" in reply.message
    assert bridge.status().counters.get("stale_commands") == 1
    assert bridge.command("stop").ok, "a command stamped now is accepted"


def test_the_stamp_bound_is_a_setting(start_bridge: Callable[..., BridgeClient]) -> None:
    bridge = start_bridge(loop=LoopSettings(max_stamp_offset_s=5.0))
    [reply] = bridge.bus.query(
        keys.ROBOT_COMMAND.key(CELL), CommandReply, RobotCommand(stamp_ns=time.time_ns() - 2 * 10**9, action="stop")
    )
    assert reply.ok, reply.message
    [reply] = bridge.bus.query(
        keys.ROBOT_COMMAND.key(CELL), CommandReply, RobotCommand(stamp_ns=time.time_ns() - 6 * 10**9, action="stop")
    )
    assert not reply.ok


def test_read_only_publishes_the_velocities_it_would_command_and_never_moves_the_robot(
    start_bridge: Callable[..., BridgeClient],
) -> None:
    start = REFERENCE_STARTS[1]
    bridge = start_bridge(read_only=True, start_joint_positions_rad=start, loop=LoopSettings(command_timeout_s=0.5))
    linear, angular = (0.03, -0.02, 0.02), (0.05, -0.05, 0.1)
    bridge.stream(linear, angular, duration_s=1.0)
    bridge.settle()
    states = list(bridge.states)
    assert all(state.read_only for state in states)
    # The simulated arm was never commanded: it did not move at all.
    assert all(state.joint_positions_rad == start and joint_speeds(state) == 0.0 for state in states)
    following = [state for state in states if state.mode == "running"]
    assert len(following) > 100
    would = np.array(following[-1].commanded_joint_velocities_rad_s)
    # What the commanding bridge would send at this configuration for this twist: the same safety chain,
    # run from rest until the acceleration ramp is over.
    twist = np.array(linear + angular)
    frame = UR5eKinematics().update(np.array(start))
    expected = np.zeros(6)
    for _ in range(1000):
        expected = limit_command(LIMITS, np.array(start), frame.position, frame.jacobian, twist, expected, 0.002).qdot
    np.testing.assert_allclose(would, expected, rtol=0.0, atol=1e-12)
    assert np.abs(would).max() > 0.05
    np.testing.assert_allclose(frame.jacobian @ would, twist, atol=1e-12)  # it would move the camera as asked
    status = bridge.status()
    assert status.details["read_only"] is True and status.details["mode"] in ("idle", "running")
    refused = bridge.command("move_to", joint_positions_rad=REFERENCE_STARTS[0])
    assert not refused.ok and "read_only" in refused.message, refused.message
    assert bridge.command("stop").ok and bridge.command("resume").ok
    bridge.settle()
    assert bridge.states[-1].joint_positions_rad == start


def test_the_bridge_publishes_the_camera_pose_of_the_calibrated_arm(
    start_bridge: Callable[..., BridgeClient], tmp_path: Path
) -> None:
    calibration = KinematicCalibration(
        delta_a_m=(0.0, 0.002, -0.001, 0.0, 0.0, 0.0), delta_alpha_rad=(0.001, 0.0, 0.0, -0.002, 0.001, 0.0)
    )
    calibration.save(path := tmp_path / "ur5e_calibration.toml")
    bridge = start_bridge(start_joint_positions_rad=REFERENCE_STARTS[1], kinematics={"calibration_file": path})
    state = bridge.states[-1]
    q = np.array(state.joint_positions_rad)
    position, rotation = UR5eKinematics(dh=calibration.dh()).camera_pose(q)
    np.testing.assert_allclose(state.camera_position_m, position, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_to_matrix(state.camera_quat_wxyz), rotation, atol=1e-9)
    nominal, _ = UR5eKinematics().camera_pose(q)
    assert np.linalg.norm(np.array(state.camera_position_m) - nominal) > 5e-4
    assert bridge.status().details["kinematics"] == f"calibrated {calibration.identifier} ({path})"
