"""UR5e kinematics against an independent numpy DH product and finite differences."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from laif.common.geometry import quat_wxyz_to_matrix, so3_exp, vee
from laif.services.robot_bridge.kinematics import (
    DEFAULT_HAND_EYE_TRANSLATION,
    JOINT_SPEED_MAX,
    UR5eKinematics,
    as_se3,
)

# The UR5e table written out again on purpose: the model must not be checked
# against its own constants.
D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

START_CONFIGURATIONS = {
    1: (0.0205, -1.4097, -2.2172, -1.0383, 2.2139, -1.2630),
    2: (0.3533, -1.2308, -1.8594, -1.5464, 1.9796, -1.5163),
    3: (1.7741, -0.9472, -1.8968, -2.1336, 1.0459, 0.5071),
}

# A mount unlike the default (rotated, offset on all axes) so that a pose or
# Jacobian silently using the default would fail.
OTHER_HAND_EYE = (np.array([0.05, -0.02, 0.15]), np.array([0.9, 0.2, -0.3, 0.25]))


def dh_matrix(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Rz(theta) Tz(d) Tx(a) Rx(alpha) as a 4x4 matrix."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array(
        [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def flange_matrix(q: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    for theta, d, a, alpha in zip(q, D, A, ALPHA, strict=True):
        out = out @ dh_matrix(theta, d, a, alpha)
    return out


def homogeneous(translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def finite_difference_jacobian(kin: UR5eKinematics, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """[d p / dq; vee(dR/dq R^T)] by central differences of camera_pose."""
    _, rotation = kin.camera_pose(q)
    jac = np.empty((6, 6))
    for i in range(6):
        step = np.zeros(6)
        step[i] = h
        p_plus, r_plus = kin.camera_pose(q + step)
        p_minus, r_minus = kin.camera_pose(q - step)
        jac[:3, i] = (p_plus - p_minus) / (2 * h)
        jac[3:, i] = vee((r_plus - r_minus) / (2 * h) @ rotation.T)
    return jac


@pytest.fixture(scope="module")
def kin() -> UR5eKinematics:
    return UR5eKinematics()


@pytest.fixture(scope="module")
def configurations() -> np.ndarray:
    rng = np.random.default_rng(20240601)
    return rng.uniform(-2 * np.pi, 2 * np.pi, size=(150, 6))


def test_flange_matches_dh_product(kin: UR5eKinematics, configurations: np.ndarray) -> None:
    for q in configurations:
        position, rotation = kin.flange_pose(q)
        expected = flange_matrix(q)
        np.testing.assert_allclose(position, expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rotation, expected[:3, :3], atol=1e-9)


def test_flange_at_zero_is_the_ur5e_home_pose(kin: UR5eKinematics) -> None:
    # Known UR5e zero pose: arm stretched along -x, flange z pointing along -y.
    position, rotation = kin.flange_pose(np.zeros(6))
    np.testing.assert_allclose(position, [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(rotation[:, 2], [0.0, -1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("hand_eye", [None, OTHER_HAND_EYE])
def test_camera_matches_dh_product_times_hand_eye(configurations: np.ndarray, hand_eye) -> None:
    kin = UR5eKinematics(hand_eye)
    if hand_eye is None:
        mount = homogeneous(np.array(DEFAULT_HAND_EYE_TRANSLATION), np.eye(3))
    else:
        mount = homogeneous(hand_eye[0], quat_wxyz_to_matrix(hand_eye[1]))
    for q in configurations:
        position, rotation = kin.camera_pose(q)
        expected = flange_matrix(q) @ mount
        np.testing.assert_allclose(position, expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rotation, expected[:3, :3], atol=1e-9)


@pytest.mark.parametrize("hand_eye", [None, OTHER_HAND_EYE])
def test_jacobian_matches_finite_differences(configurations: np.ndarray, hand_eye) -> None:
    kin = UR5eKinematics(hand_eye)
    for q in configurations[:40]:
        np.testing.assert_allclose(kin.camera_jacobian(q), finite_difference_jacobian(kin, q), atol=1e-6)


def test_pose_and_jacobian_follow_the_same_hand_eye(configurations: np.ndarray) -> None:
    default, other = UR5eKinematics(), UR5eKinematics(OTHER_HAND_EYE)
    for q in configurations[:20]:
        p_flange, r_flange = default.flange_pose(q)
        p_default, _ = default.camera_pose(q)
        p_other, _ = other.camera_pose(q)
        # Same arm, different mount: the angular rows agree, and the linear
        # rows differ exactly by the lever arm omega x (p_camera - p_flange).
        j_default, j_other = default.camera_jacobian(q), other.camera_jacobian(q)
        np.testing.assert_allclose(j_default[3:], j_other[3:], atol=1e-12)
        lever = p_other - p_default
        np.testing.assert_allclose(j_other[:3] - j_default[:3], -np.cross(lever, j_default[3:].T).T, atol=1e-12)
        np.testing.assert_allclose(p_other - p_flange, r_flange @ OTHER_HAND_EYE[0], atol=1e-12)
    assert not np.allclose(j_default[:3], j_other[:3], atol=1e-3)


def test_hand_eye_forms_agree() -> None:
    translation, quaternion = OTHER_HAND_EYE
    rotation = quat_wxyz_to_matrix(quaternion)
    reference = UR5eKinematics((translation, quaternion))
    q = np.array(START_CONFIGURATIONS[2])
    expected_position, expected_rotation = reference.camera_pose(q)
    for form in (
        (translation, rotation),
        homogeneous(translation, rotation),
        pin.SE3(rotation, translation),
    ):
        position, rotation_out = UR5eKinematics(form).camera_pose(q)
        np.testing.assert_allclose(position, expected_position, atol=1e-12)
        np.testing.assert_allclose(rotation_out, expected_rotation, atol=1e-12)
    np.testing.assert_allclose(reference.hand_eye.homogeneous, homogeneous(translation, rotation), atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [
        (np.zeros(3), 2.0 * np.eye(3)),
        (np.zeros(3), np.diag([1.0, 1.0, -1.0])),
        (np.zeros(2), np.eye(3)),
        (np.array([0.0, np.nan, 0.0]), np.eye(3)),
        np.ones((4, 4)),
    ],
)
def test_invalid_hand_eye_is_rejected(bad) -> None:
    with pytest.raises(ValueError):
        as_se3(bad)


def test_hand_eye_is_copied() -> None:
    mount = pin.SE3(so3_exp(np.array([0.1, 0.2, 0.3])), np.array([0.0, 0.0, 0.1]))
    kin = UR5eKinematics(mount)
    before = kin.camera_pose(np.zeros(6))[0]
    mount.translation = np.array([1.0, 1.0, 1.0])
    np.testing.assert_array_equal(kin.camera_pose(np.zeros(6))[0], before)


def test_results_do_not_alias_the_reused_data(kin: UR5eKinematics) -> None:
    first = kin.update(np.array(START_CONFIGURATIONS[1]))
    kept = [a.copy() for a in first]
    kin.update(np.array(START_CONFIGURATIONS[3]))
    for array, copy in zip(first, kept, strict=True):
        np.testing.assert_array_equal(array, copy)


def test_update_is_pose_plus_jacobian(kin: UR5eKinematics) -> None:
    q = np.array(START_CONFIGURATIONS[1])
    state = kin.update(q)
    position, rotation = kin.camera_pose(q)
    np.testing.assert_array_equal(state.position, position)
    np.testing.assert_array_equal(state.rotation, rotation)
    np.testing.assert_array_equal(state.jacobian, kin.camera_jacobian(q))


@pytest.mark.parametrize("q", [np.zeros(5), np.full(6, np.nan)])
def test_invalid_configuration_is_rejected(kin: UR5eKinematics, q: np.ndarray) -> None:
    with pytest.raises(ValueError):
        kin.update(q)


# Measured with the default hand-eye; documented in the kinematics module.
@pytest.mark.parametrize("rep, height", [(1, 0.2237), (2, 0.3942), (3, 0.4295)])
def test_reference_start_configurations_put_the_camera_above_the_table(
    kin: UR5eKinematics, rep: int, height: float
) -> None:
    position, rotation = kin.camera_pose(np.array(START_CONFIGURATIONS[rep]))
    assert position[2] > 0.2
    assert position[2] == pytest.approx(height, abs=1e-4)
    # The optical axis points down and reaches the table near the pivot (0.27, 0.15, 0).
    axis = rotation[:, 2]
    assert axis[2] < -0.7
    hit = position - position[2] / axis[2] * axis
    assert np.linalg.norm(hit[:2] - np.array([0.27, 0.15])) < 0.25


def test_joint_limits(kin: UR5eKinematics) -> None:
    np.testing.assert_array_equal(kin.joint_lower, np.full(6, -2 * np.pi))
    np.testing.assert_array_equal(kin.joint_upper, np.full(6, 2 * np.pi))
    assert kin.joint_speed_max == JOINT_SPEED_MAX == np.pi
    np.testing.assert_array_equal(kin.model.upperPositionLimit, kin.joint_upper)
    np.testing.assert_array_equal(kin.model.velocityLimit, np.full(6, np.pi))
    with pytest.raises(ValueError):
        kin.joint_upper[0] = 10.0
