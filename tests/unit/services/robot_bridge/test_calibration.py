"""The UR5e's factory kinematic calibration: the primary interface's KinematicsInfo, the file, the calibrated model.

The byte streams are built here from the documented format (big-endian:
message = int32 length incl. header, uint8 type; a Robot State message's
sub-packages = uint32 length incl. header, uint8 type; KinematicsInfo =
uint32 checksum[6], double theta[6], a[6], d[6], alpha[6], calibration
status), not from the module's own constants. The calibrated pinocchio model
is checked against a plain numpy DH chain written here, and against an arm
described physically (each link's next joint axis tilted and offset) whose DH
table this file derives itself, as a controller would report it.
"""

from __future__ import annotations

import socket
import struct
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import tomli_w
from hypothesis import given, settings
from hypothesis import strategies as st

from laif import cli
from laif.common.errors import SettingsError
from laif.common.service import load_settings
from laif.services.robot_bridge.calibration import (
    CalibrationError,
    KinematicCalibration,
    PrimaryStream,
    correction_size,
    kinematics_info_in,
    read_kinematics_info,
)
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings
from laif.services.robot_bridge.kinematics import NOMINAL_DH, DHParameters, UR5eKinematics

# The nominal UR5e table written out again on purpose (the model must not be checked against its own constants).
NOMINAL_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
NOMINAL_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
NOMINAL_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

#: A typical UR5e calibration, as its controller would report it: a UR5e with the per-link joint-axis errors
#: (0.2 to 1.7 mm, 0.4 to 7 mrad) of a real UR10e arm (the calibration published in Universal Robots'
#: ur_calibration tests), carried over link by link and expressed as DH deltas against the nominal UR5e. The
#: nearly parallel shoulder, elbow and wrist-1 axes give d deltas of hundreds of metres and theta deltas of
#: about a radian that cancel; everything else is sub-millimetre and milliradians.
TYPICAL = KinematicCalibration(
    source="derived",
    calibration_status=2,
    joint_checksums=(1, 2, 3, 4, 5, 6),
    delta_theta_rad=(
        1.5961352531693174e-07,
        -0.9172096215288299,
        0.8461760062854079,
        0.07102990294243924,
        -1.6425897652611678e-06,
        9.172861007890444e-08,
    ),
    delta_a_m=(
        0.0001086510686279304,
        0.16675287498998825,
        0.001354000022563584,
        2.6307613087346865e-05,
        3.9663863248774e-06,
        0.0,
    ),
    delta_d_m=(
        -0.00014489497511807614,
        210.45892421351482,
        -214.8592857638219,
        4.400232337356133,
        -4.4823264309726274e-05,
        -0.000870714027899025,
    ),
    delta_alpha_rad=(
        -0.0004447819528419217,
        -0.0016021511253121424,
        0.00631917793331092,
        -0.0016505524734082844,
        0.0007636825155450389,
        0.0,
    ),
)

JOINTS = st.lists(st.floats(-2 * np.pi, 2 * np.pi), min_size=6, max_size=6).map(np.array)


# --- an independent DH chain ------------------------------------------------------------------------------


def dh_matrix(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st_, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [[ct, -st_ * ca, st_ * sa, a * ct], [st_, ct * ca, -ct * sa, a * st_], [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]]
    )


def flange_matrix(q: np.ndarray, theta, d, a, alpha) -> np.ndarray:
    out = np.eye(4)
    for values in zip(q, theta, d, a, alpha, strict=True):
        out = out @ dh_matrix(values[0] + values[1], *values[2:])
    return out


def nominal_flange(q: np.ndarray) -> np.ndarray:
    return flange_matrix(q, (0.0,) * 6, NOMINAL_D, NOMINAL_A, NOMINAL_ALPHA)


def calibrated_flange(q: np.ndarray, calibration: KinematicCalibration) -> np.ndarray:
    return flange_matrix(
        q,
        calibration.delta_theta_rad,
        np.add(NOMINAL_D, calibration.delta_d_m),
        np.add(NOMINAL_A, calibration.delta_a_m),
        np.add(NOMINAL_ALPHA, calibration.delta_alpha_rad),
    )


def homogeneous(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, position
    return out


# --- the primary interface's byte stream, per its documentation ----------------------------------------------


def message(kind: int, body: bytes) -> bytes:
    return struct.pack(">iB", 5 + len(body), kind) + body


def sub_package(kind: int, payload: bytes) -> bytes:
    return struct.pack(">IB", 5 + len(payload), kind) + payload


def kinematics_payload(
    dh: DHParameters, checksums=(11, 22, 33, 44, 55, 66), status: int | None = 2, status_format: str = ">I"
) -> bytes:
    payload = struct.pack(">6I", *checksums)
    for row in (dh.theta, dh.a, dh.d, dh.alpha):  # the documented order: theta, a, d, alpha
        payload += struct.pack(">6d", *row)
    return payload + (b"" if status is None else struct.pack(status_format, status))


def primary_stream(dh: DHParameters, **kinematics: object) -> bytes:
    """What a controller sends on connection: a version message, robot states, the KinematicsInfo in one."""
    version = message(20, struct.pack(">QbB", 1_700_000_000_000, -2, 3) + b"\x09URControl" + bytes([5, 15, 0, 0]))
    robot_mode = sub_package(0, bytes(range(42)))
    joint_data = sub_package(1, b"\x01" * (6 * 41))
    configuration = sub_package(6, b"\x02" * 440)
    unknown = sub_package(99, b"future")
    text = message(20, struct.pack(">QbB", 1_700_000_000_100, -2, 0) + b"hello")
    without = message(16, robot_mode + joint_data)
    with_kinematics = message(
        16, robot_mode + joint_data + sub_package(5, kinematics_payload(dh, **kinematics)) + configuration + unknown
    )
    return version + without + text + with_kinematics + without


def pieces(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({0, len(data), *(cut % (len(data) + 1) for cut in cuts)})
    return [data[a:b] for a, b in zip(points, points[1:], strict=False)]


def parse(chunks: list[bytes]):
    stream = PrimaryStream()
    return kinematics_info_in(message for chunk in chunks for message in stream.feed(chunk))


DELTA = st.floats(-3e-3, 3e-3)


@settings(max_examples=60, deadline=None)
@given(deltas=st.lists(DELTA, min_size=24, max_size=24), cuts=st.lists(st.integers(0, 10_000), max_size=30))
def test_a_primary_stream_in_any_pieces_parses_to_the_given_deltas(deltas: list[float], cuts: list[int]) -> None:
    theta, da, dd, dalpha = (deltas[i : i + 6] for i in range(0, 24, 6))
    reported = DHParameters(
        tuple(theta), tuple(np.add(NOMINAL_D, dd)), tuple(np.add(NOMINAL_A, da)), tuple(np.add(NOMINAL_ALPHA, dalpha))
    )
    info = parse(pieces(primary_stream(reported), cuts))
    assert info is not None
    assert info.dh == reported and info.checksums == (11, 22, 33, 44, 55, 66) and info.calibration_status == 2
    calibration = KinematicCalibration.from_kinematics_info(info, source="robot:30001")
    for got, given_ in (
        (calibration.delta_theta_rad, theta),
        (calibration.delta_a_m, da),
        (calibration.delta_d_m, dd),
        (calibration.delta_alpha_rad, dalpha),
    ):
        np.testing.assert_allclose(got, given_, rtol=0.0, atol=1e-15)


@pytest.mark.parametrize(("status", "status_format", "expected"), [(2, ">I", 2), (1, ">B", 1), (None, "", None)])
def test_the_calibration_status_is_read_as_four_bytes_or_one_or_absent(status, status_format, expected) -> None:
    info = parse([primary_stream(NOMINAL_DH, status=status, status_format=status_format)])
    assert info is not None and info.calibration_status == expected and info.dh == NOMINAL_DH


def test_the_typical_calibration_survives_the_wire_bit_for_bit() -> None:
    info = parse([primary_stream(TYPICAL.dh())])
    assert info is not None and info.dh == TYPICAL.dh()


@pytest.mark.parametrize(
    ("data", "problem"),
    [
        (struct.pack(">iB", 3, 16), "length 3"),
        (struct.pack(">iB", 1 << 30, 16), "length"),
        (message(16, sub_package(5, b"\x00" * 40)), "KinematicsInfo of 40 bytes"),
        (message(16, struct.pack(">IB", 500, 5) + b"\x00" * 20), "sub-package of type 5 with length 500"),
        (message(16, sub_package(5, kinematics_payload(NOMINAL_DH._replace(d=(float("nan"),) * 6)))), "non-finite"),
    ],
)
def test_a_malformed_stream_is_an_error_naming_the_problem(data: bytes, problem: str) -> None:
    with pytest.raises(CalibrationError, match=problem):
        parse([data])


def test_a_stream_without_kinematics_info_yields_none() -> None:
    assert parse([message(20, b"version"), message(16, sub_package(0, b"\x00" * 42))]) is None


# --- over TCP ----------------------------------------------------------------------------------------------


@contextmanager
def primary_server(data: bytes, piece_bytes: int = 97, close_after: bool = True) -> Iterator[int]:
    """A TCP server on loopback that sends ``data`` in small pieces to its first client; yields its port."""
    listener = socket.create_server(("127.0.0.1", 0))
    received: list[bytes] = []

    def serve() -> None:
        try:
            connection, _ = listener.accept()
        except OSError:
            return
        with connection:
            try:
                for start in range(0, len(data), piece_bytes):
                    connection.sendall(data[start : start + piece_bytes])
                connection.settimeout(0.5)
                received.append(connection.recv(1024))
            except OSError:  # the reader had what it wanted and hung up, or sent nothing within 0.5 s
                pass
            if not close_after:
                stop.wait(5.0)

    stop = threading.Event()
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1]
    finally:
        stop.set()
        listener.close()
        thread.join(5.0)
    assert received in ([], [b""]), "the reader sent something to the robot"


def test_read_kinematics_info_from_a_controller_on_loopback() -> None:
    with primary_server(primary_stream(TYPICAL.dh())) as port:
        info = read_kinematics_info("127.0.0.1", port, timeout_s=5.0)
    assert info.dh == TYPICAL.dh() and info.calibration_status == 2


def test_no_kinematics_info_within_the_timeout_says_what_arrived() -> None:
    chatter = message(20, b"version") + message(16, sub_package(0, b"\x00" * 42))
    with primary_server(chatter, close_after=False) as port:
        with pytest.raises(CalibrationError, match=r"no KinematicsInfo .* within 0.5 s .*1 of type 16, 1 of type 20"):
            read_kinematics_info("127.0.0.1", port, timeout_s=0.5)


def test_a_closed_connection_or_no_server_is_an_error() -> None:
    with primary_server(message(20, b"version")) as port:
        with pytest.raises(CalibrationError, match="closed the connection.*30011"):
            read_kinematics_info("127.0.0.1", port, timeout_s=5.0)
    with socket.create_server(("127.0.0.1", 0)) as unused:
        port = unused.getsockname()[1]
    with pytest.raises(CalibrationError, match=f"cannot read the primary interface at 127.0.0.1:{port}"):
        read_kinematics_info("127.0.0.1", port, timeout_s=2.0)


# --- the file and the settings -------------------------------------------------------------------------------


def test_the_file_round_trips_exactly(tmp_path: Path) -> None:
    path = tmp_path / "ur5e_calibration.toml"
    TYPICAL.save(path)
    loaded = KinematicCalibration.load(path)
    assert loaded == TYPICAL and loaded.dh() == TYPICAL.dh() and loaded.identifier == TYPICAL.identifier
    assert "[kinematics]" in path.read_text() and not list(tmp_path.glob(".*partial"))


def test_a_broken_or_foreign_calibration_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "calibration.toml"
    path.write_text("delta_a_m = [0.0, 0.0]\n")
    with pytest.raises(CalibrationError, match="delta_a_m"):
        KinematicCalibration.load(path)
    path.write_text("not toml [")
    with pytest.raises(CalibrationError, match="cannot read"):
        KinematicCalibration.load(path)
    # Another arm's deltas (a 5 cm longer upper arm) on a UR5e: the flange would move by centimetres.
    foreign = TYPICAL.model_dump()
    foreign["delta_a_m"] = (foreign["delta_a_m"][0], foreign["delta_a_m"][1] - 0.05, *foreign["delta_a_m"][2:])
    path.write_text(tomli_w.dumps(foreign))
    with pytest.raises(CalibrationError, match="not a UR5e's calibration"):
        KinematicCalibration.load(path)


def test_the_bridge_settings_name_the_calibration_file(tmp_path: Path) -> None:
    calibration_file = tmp_path / "ur5e_calibration.toml"
    TYPICAL.save(calibration_file)
    settings_file = tmp_path / "robot_bridge.toml"
    settings_file.write_text(f'[kinematics]\ncalibration_file = "{calibration_file}"\n')
    settings = load_settings(RobotBridgeSettings, SERVICE_NAME, settings_file)
    assert settings.kinematics.dh() == TYPICAL.dh() and settings.kinematics.calibration == TYPICAL
    assert RobotBridgeSettings().kinematics.dh() == NOMINAL_DH
    settings_file.write_text(f'[kinematics]\ncalibration_file = "{tmp_path / "missing.toml"}"\n')
    with pytest.raises(SettingsError, match=r"kinematics\.calibration_file.*cannot read the calibration file"):
        load_settings(RobotBridgeSettings, SERVICE_NAME, settings_file)


def test_laif_robot_bridge_calibration_writes_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    output = tmp_path / "ur5e_calibration.toml"
    with primary_server(primary_stream(TYPICAL.dh())) as port:
        code = cli.main(["robot-bridge", "calibration", "--host", "127.0.0.1", "--port", str(port), "-o", str(output)])
    assert code == 0
    report = capsys.readouterr().out
    assert "linearised" in report and "the flange moves by" in report and str(output) in report
    loaded = KinematicCalibration.load(output)
    assert loaded.source == f"127.0.0.1:{port}" and loaded.calibration_status == 2 and loaded.read_at
    np.testing.assert_allclose(loaded.dh(), TYPICAL.dh(), rtol=0.0, atol=1e-12)
    with socket.create_server(("127.0.0.1", 0)) as unused:
        port = unused.getsockname()[1]
    assert cli.main(["robot-bridge", "calibration", "--host", "127.0.0.1", "--port", str(port)]) == 1
    assert "laif robot-bridge: error: cannot read the primary interface" in capsys.readouterr().err


# --- the calibrated model ----------------------------------------------------------------------------------


def test_zero_deltas_give_exactly_the_nominal_model() -> None:
    assert KinematicCalibration().dh() == NOMINAL_DH
    nominal, zero = UR5eKinematics(), UR5eKinematics(dh=KinematicCalibration().dh())
    assert not zero.calibrated and TYPICAL.dh() != NOMINAL_DH and UR5eKinematics(dh=TYPICAL.dh()).calibrated
    for a, b in zip(nominal.model.jointPlacements, zero.model.jointPlacements, strict=True):
        np.testing.assert_array_equal(a.homogeneous, b.homogeneous)
    for q in np.random.default_rng(3).uniform(-2 * np.pi, 2 * np.pi, size=(50, 6)):
        for x, y in zip(nominal.update(q), zero.update(q), strict=True):
            np.testing.assert_array_equal(x, y)


@settings(max_examples=150, deadline=None)
@given(q=JOINTS, deltas=st.lists(DELTA, min_size=24, max_size=24))
def test_small_deltas_move_the_flange_as_the_dh_chain_says(q: np.ndarray, deltas: list[float]) -> None:
    theta, da, dd, dalpha = (tuple(deltas[i : i + 6]) for i in range(0, 24, 6))
    dh = DHParameters(
        theta, tuple(np.add(NOMINAL_D, dd)), tuple(np.add(NOMINAL_A, da)), tuple(np.add(NOMINAL_ALPHA, dalpha))
    )
    expected = flange_matrix(q, theta, dh.d, dh.a, dh.alpha)
    position, rotation = UR5eKinematics(dh=dh).flange_pose(q)
    np.testing.assert_allclose(position, expected[:3, 3], rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(rotation, expected[:3, :3], rtol=0.0, atol=1e-9)
    # The correction itself, calibrated minus nominal, is the chain's.
    nominal_position, _ = UR5eKinematics().flange_pose(q)
    np.testing.assert_allclose(
        position - nominal_position, expected[:3, 3] - nominal_flange(q)[:3, 3], rtol=0.0, atol=1e-9
    )


@settings(max_examples=150, deadline=None)
@given(q=JOINTS)
def test_the_typical_calibration_matches_the_dh_chain_despite_its_huge_deltas(q: np.ndarray) -> None:
    kinematics = UR5eKinematics(dh=TYPICAL.dh())
    expected = calibrated_flange(q, TYPICAL)
    position, rotation = kinematics.flange_pose(q)
    np.testing.assert_allclose(position, expected[:3, 3], rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(rotation, expected[:3, :3], rtol=0.0, atol=1e-9)
    # The camera rides on the calibrated flange.
    camera_position, camera_rotation = kinematics.camera_pose(q)
    mount = homogeneous(np.array([0.0, 0.035, 0.1]), np.eye(3))
    np.testing.assert_allclose(camera_position, (expected @ mount)[:3, 3], rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(camera_rotation, expected[:3, :3], rtol=0.0, atol=1e-9)
    moved = np.linalg.norm(position - nominal_flange(q)[:3, 3])
    assert 1e-6 < moved < 0.005


def test_the_typical_correction_is_a_few_millimetres_and_milliradians() -> None:
    # The figures of the README (robot bridge, "factory calibration").
    size = correction_size(TYPICAL.dh())
    assert 1.0 < size.position_median_mm < 2.0 and size.position_max_mm < 4.0
    assert 5.0 < size.rotation_median_mrad < 8.0 and size.rotation_max_mrad < 12.0
    assert correction_size(NOMINAL_DH).position_max_mm == 0.0


def test_the_calibrated_joint_frames_sit_on_the_physical_joints() -> None:
    calibrated, nominal = UR5eKinematics(dh=TYPICAL.dh()), UR5eKinematics()
    data, nominal_data = calibrated.model.createData(), nominal.model.createData()
    pin.forwardKinematics(calibrated.model, data, np.zeros(6))
    pin.forwardKinematics(nominal.model, nominal_data, np.zeros(6))
    for joint in range(1, 7):
        assert np.linalg.norm(data.oMi[joint].translation - nominal_data.oMi[joint].translation) < 0.002
    # Taken straight from the DH table, the elbow's frame would be 210 m out along its axis.
    assert max(abs(d) for d in TYPICAL.dh().d) > 200.0


def test_the_calibrated_jacobian_matches_finite_differences() -> None:
    kinematics = UR5eKinematics(dh=TYPICAL.dh())
    step = 1e-6
    for q in np.random.default_rng(5).uniform(-np.pi, np.pi, size=(20, 6)):
        _, rotation = kinematics.camera_pose(q)
        expected = np.empty((6, 6))
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = step
            p_plus, r_plus = kinematics.camera_pose(q + dq)
            p_minus, r_minus = kinematics.camera_pose(q - dq)
            expected[:3, i] = (p_plus - p_minus) / (2 * step)
            skew = (r_plus - r_minus) / (2 * step) @ rotation.T
            expected[3:, i] = (skew[2, 1], skew[0, 2], skew[1, 0])
        np.testing.assert_allclose(kinematics.camera_jacobian(q), expected, atol=1e-6)


# --- a physically described arm, and the DH table a controller would report for it -------------------------


def rotation_about(axis_angle: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(axis_angle))
    if angle == 0.0:
        return np.eye(3)
    k = axis_angle / angle
    skew = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


def rz(angle: float) -> np.ndarray:
    return homogeneous(np.zeros(3), rotation_about(np.array([0.0, 0.0, angle])))


def physical_errors(seed: int) -> list[np.ndarray]:
    """Per-link errors of the size a factory calibration finds: the next joint axis tilted 0.3..7 mrad and
    offset up to 2 mm; the flange (on joint 6's axis) turned and offset along it."""
    rng = np.random.default_rng(seed)
    errors = []
    for _ in range(5):
        direction = rng.normal(size=3)
        tilt = rotation_about(direction / np.linalg.norm(direction) * rng.uniform(3e-4, 7e-3))
        errors.append(homogeneous(rng.uniform(-2e-3, 2e-3, 3), tilt))
    errors.append(rz(rng.uniform(-1e-3, 1e-3)) @ homogeneous(np.array([0.0, 0.0, rng.uniform(-1e-3, 1e-3)]), np.eye(3)))
    return errors


def physical_flange(q: np.ndarray, errors: list[np.ndarray]) -> np.ndarray:
    """Each link: the joint's rotation, the nominal link, then the link's error."""
    out = np.eye(4)
    for i in range(6):
        out = out @ rz(q[i]) @ dh_matrix(0.0, NOMINAL_D[i], NOMINAL_A[i], NOMINAL_ALPHA[i]) @ errors[i]
    return out


def reported_dh(errors: list[np.ndarray]) -> DHParameters:
    """The DH table of the physical arm, from its joint axes at q = 0 (common normals between successive
    axes; the x axes' signs as in the nominal table), as the controller reports it."""
    axes = [np.eye(4)]
    for i in range(6):
        axes.append(axes[-1] @ dh_matrix(0.0, NOMINAL_D[i], NOMINAL_A[i], NOMINAL_ALPHA[i]) @ errors[i])
    nominal = [np.eye(4)]
    for i in range(6):
        nominal.append(nominal[-1] @ dh_matrix(0.0, NOMINAL_D[i], NOMINAL_A[i], NOMINAL_ALPHA[i]))
    rows: list[tuple[float, float, float, float]] = []
    frame = np.eye(4)
    for k in range(1, 6):
        z_prev, o_prev, x_prev = frame[:3, 2], frame[:3, 3], frame[:3, 0]
        z, p = axes[k][:3, 2], axes[k][:3, 3]
        normal = np.cross(z_prev, z)
        x = normal / np.linalg.norm(normal)
        x = x if x @ nominal[k][:3, 0] >= 0.0 else -x
        # Foot of the common normal on the previous axis: o_prev + d z_prev.
        d = float(np.cross(p - o_prev, z) @ normal / (normal @ normal))
        a = float(x @ (p - o_prev))
        theta = float(np.arctan2(z_prev @ np.cross(x_prev, x), x_prev @ x))
        alpha = float(np.arctan2(x @ np.cross(z_prev, z), z_prev @ z))
        rows.append((theta, d, a, alpha))
        frame = homogeneous(o_prev + d * z_prev + a * x, np.column_stack([x, np.cross(z, x), z]))
    flange = axes[6]
    assert np.linalg.norm(np.cross(frame[:3, 2], flange[:3, 2])) < 1e-12
    theta6 = float(np.arctan2(frame[:3, 2] @ np.cross(frame[:3, 0], flange[:3, 0]), frame[:3, 0] @ flange[:3, 0]))
    rows.append((theta6, float(frame[:3, 2] @ (flange[:3, 3] - frame[:3, 3])), 0.0, 0.0))
    theta, d, a, alpha = zip(*rows, strict=True)
    return DHParameters(theta, d, a, alpha)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), q=JOINTS)
def test_the_reported_table_of_a_physical_arm_makes_a_model_of_that_arm(seed: int, q: np.ndarray) -> None:
    errors = physical_errors(seed)
    info = parse([primary_stream(reported_dh(errors))])
    assert info is not None
    calibration = KinematicCalibration.from_kinematics_info(info)
    position, rotation = UR5eKinematics(dh=calibration.dh()).flange_pose(q)
    expected = physical_flange(q, errors)
    np.testing.assert_allclose(position, expected[:3, 3], rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(rotation, expected[:3, :3], rtol=0.0, atol=1e-9)
