"""Every message round-trips; every kind of bad payload is rejected naming the field."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from laif.common.errors import InvalidMessage
from laif.common.keys import TOPICS, cell_of, topic_for_key
from laif.common.messages import (
    ALL_MESSAGES,
    MAX_TWIST_ANGULAR_RAD_S,
    MAX_TWIST_LINEAR_M_S,
    MIN_SPEED_SCALE,
    CameraTwistCommand,
    FusionEstimate,
    RobotCommand,
    RobotState,
    is_symmetric_positive_definite_3x3,
)
from laif.common.samples import sample_messages

SAMPLES = sample_messages(covariance_ticks=5)


def test_samples_cover_every_message_type() -> None:
    assert set(SAMPLES) == {m.__name__ for m in ALL_MESSAGES}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_is_exact(name: str) -> None:
    message = SAMPLES[name]
    decoded = type(message).decode(message.encode())
    assert decoded == message
    assert decoded.encode() == message.encode()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_json_schema_validates_the_encoded_message(name: str) -> None:
    message = SAMPLES[name]
    jsonschema.validate(json.loads(message.encode()), type(message).model_json_schema())


def robot_state_json(**overrides: object) -> bytes:
    data = json.loads(SAMPLES["RobotState"].encode())
    data.update(overrides)
    return json.dumps(data).encode()


@pytest.mark.parametrize(
    ("payload", "field", "reason"),
    [
        (b"\x00\xff\x13garbage", "", "Invalid JSON"),
        (b'{"stamp_ns": 1', "", "Invalid JSON"),
        (b"[1, 2, 3]", "", "should be an object"),
        (robot_state_json(camera_position_m=[0.1, float("nan"), 0.3]), "camera_position_m.1", "finite"),
        (robot_state_json(camera_position_m=[0.1, float("inf"), 0.3]), "camera_position_m.1", "finite"),
        (robot_state_json(joint_positions_rad=[0.0] * 5), "joint_positions_rad.5", "required"),
        (robot_state_json(joint_positions_rad=[0.0] * 7), "joint_positions_rad", "at most 6"),
        (robot_state_json(camera_quat_wxyz=[1.0, 0.1, 0.0, 0.0]), "camera_quat_wxyz", "quaternion norm"),
        (robot_state_json(camera_quat_wxyz=[0.0, 0.0, 0.0, 0.0]), "camera_quat_wxyz", "quaternion norm"),
        (robot_state_json(schema_version=2), "schema_version", "unsupported schema version 2"),
        (robot_state_json(mode="dancing"), "mode", "Input should be"),
        (robot_state_json(unexpected=1), "unexpected", "Extra inputs"),
        (robot_state_json(stamp_ns=-5), "stamp_ns", "greater than or equal"),
    ],
)
def test_bad_payload_is_rejected_naming_the_field(payload: bytes, field: str, reason: str) -> None:
    with pytest.raises(InvalidMessage) as info:
        RobotState.decode(payload)
    assert info.value.field == field
    assert reason in info.value.reason
    assert "RobotState" in str(info.value)


def estimate_with_covariance(matrix: list[list[float]]) -> bytes:
    data = json.loads(SAMPLES["FusionEstimate"].encode())
    data["covariance_m2"] = matrix
    return json.dumps(data).encode()


@pytest.mark.parametrize(
    "matrix",
    [
        [[1e-4, 2e-5, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]],  # not symmetric
        [[1e-4, 0.0, 0.0], [0.0, -1e-4, 0.0], [0.0, 0.0, 1e-4]],  # indefinite
        [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]],  # positive diagonal, indefinite
        [[1e-4, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1e-4]],  # singular
        [[1e-4, 0.0], [0.0, 1e-4]],  # wrong shape
    ],
)
def test_covariance_must_be_symmetric_positive_definite(matrix: list[list[float]]) -> None:
    with pytest.raises(InvalidMessage) as info:
        FusionEstimate.decode(estimate_with_covariance(matrix))
    assert info.value.field.startswith("covariance_m2")


def test_spd_check_agrees_with_eigenvalues() -> None:
    rng = np.random.default_rng(7)
    for _ in range(2000):
        a = rng.normal(size=(3, 3))
        a = a + a.T if rng.random() < 0.5 else a @ a.T
        expected = bool(np.all(np.linalg.eigvalsh(a) > 0))
        assert is_symmetric_positive_definite_3x3(tuple(map(tuple, a.tolist()))) == expected


def test_robot_command_rejects_joint_targets_outside_hardware_range() -> None:
    with pytest.raises(InvalidMessage) as info:
        RobotCommand.from_fields(stamp_ns=1, action="move_to", joint_positions_rad=(0, 0, 7.0, 0, 0, 0))
    assert info.value.field == "joint_positions_rad"


def test_every_published_key_maps_back_to_its_topic() -> None:
    for topic in TOPICS:
        if topic.kind != "publish":
            continue
        key = topic.key("lab1", camera="cam0")
        assert topic_for_key(key) is topic
        assert cell_of(key) == "lab1"
    assert topic_for_key("laif/lab1/unknown/thing") is None
    assert cell_of("/tf") == cell_of("laif/lab1") == cell_of("other/lab1/x") == ""


def test_key_chunks_reject_wildcards_and_slashes() -> None:
    from laif.common.errors import SettingsError
    from laif.common.keys import FINGERTIP

    for bad in ("**", "a/b", "cam 0", "$x", ""):
        with pytest.raises(SettingsError):
            FINGERTIP.key("lab1", camera=bad)


TWIST = CameraTwistCommand(stamp_ns=1, linear_m_s=(0.05, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.25))


@pytest.mark.parametrize("replacement", [b"true", b'"0.05"', b"null"])
def test_commands_parse_numbers_strictly(replacement: bytes) -> None:
    with pytest.raises(InvalidMessage, match="linear_m_s.0"):
        CameraTwistCommand.decode(TWIST.encode().replace(b"0.05", replacement, 1))
    move = RobotCommand(stamp_ns=1, action="move_to", speed_scale=0.5).encode()
    with pytest.raises(InvalidMessage, match="speed_scale"):
        RobotCommand.decode(move.replace(b"0.5", replacement))
    # A whole number is still a number: JSON writers print 1.0 as 1.
    assert RobotCommand.decode(move.replace(b"0.5", b"1")).speed_scale == 1.0
    with pytest.raises(InvalidMessage, match="stamp_ns"):
        CameraTwistCommand.decode(TWIST.encode().replace(b'"stamp_ns":1', b'"stamp_ns":1.0'))


def test_speed_scale_and_twist_norms_are_bounded() -> None:
    with pytest.raises(InvalidMessage, match="speed_scale"):
        RobotCommand.from_fields(stamp_ns=1, action="move_to", speed_scale=1e-300)
    assert RobotCommand.from_fields(stamp_ns=1, action="move_to", speed_scale=MIN_SPEED_SCALE).speed_scale > 0
    with pytest.raises(InvalidMessage, match="linear_m_s"):
        CameraTwistCommand.from_fields(stamp_ns=1, linear_m_s=(0.8, 0.8, 0.0), angular_rad_s=(0.0, 0.0, 0.0))
    with pytest.raises(InvalidMessage, match="angular_rad_s"):
        CameraTwistCommand.from_fields(stamp_ns=1, linear_m_s=(0.0, 0.0, 0.0), angular_rad_s=(0.0, 0.0, -3.2))
    fastest = CameraTwistCommand.from_fields(
        stamp_ns=1, linear_m_s=(MAX_TWIST_LINEAR_M_S, 0.0, 0.0), angular_rad_s=(0.0, MAX_TWIST_ANGULAR_RAD_S, 0.0)
    )
    assert CameraTwistCommand.decode(fastest.encode()) == fastest


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_sample_fits_its_payload_bound(name: str) -> None:
    message = SAMPLES[name]
    assert len(message.encode()) <= type(message).MAX_PAYLOAD_BYTES
