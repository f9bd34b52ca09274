"""UR5e forward kinematics and camera Jacobian with pinocchio.

The model is built from a Denavit-Hartenberg table of the UR5e,
``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``: by default the nominal
table of Universal Robots (every ``theta_i = 0``), or the arm's own factory
calibration (:class:`DHParameters` from
:mod:`~laif.services.robot_bridge.calibration`: the nominal table plus the
controller's per-joint deltas). The world frame is the robot base frame and
the ``flange`` frame is the DH frame after joint 6 (z out of the tool flange).

A calibrated table is not a tidy one: the shoulder, elbow and wrist-1 axes are
nominally parallel, so a tilt of a milliradian puts their common normals, and
with them the DH frames, metres or hundreds of metres away along the axes
(``d`` deltas of +439 m and -446 m that cancel). As Universal Robots'
``ur_calibration`` does for its URDF, the model slides every joint frame along
its own axis back to the point of the axis nearest the joint's nominal
position (and the child's placement by the opposite amount): a sliding along a
revolute axis commutes with the rotation about it, so the flange and camera
frames are unchanged, and the joint frames sit on the physical joints.

The ``camera`` frame is
``flange * hand_eye``: the hand-eye transform is stored once, as the placement
of the model's camera frame, and both the pose and the Jacobian are read from
that frame, so they cannot disagree (the reference used one offset for the
pose and another for the Jacobian).

Camera frame convention: OpenCV optical frame (x right, y down, z forward).
The default hand-eye has the optical axis along the flange z axis (identity
rotation) and the optical centre 0.1 m out along flange z and 0.035 m along
flange y. It is a nominal mount, not a calibration: pass the calibrated
transform for a real cell. With it the camera sits 0.224 m, 0.394 m and
0.430 m above the base plane at the three reference start configurations of
SPEC section 6, and the optical axis hits the table (z = 0) near the pivot
(0.27, 0.15, 0).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray, quat_wxyz_to_matrix

#: Standard DH parameters of the UR5e (metres, radians), joints 1..6.
DH_D: tuple[float, ...] = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A: tuple[float, ...] = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA: tuple[float, ...] = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)

N_JOINTS = 6


class DHParameters(NamedTuple):
    """A UR arm's DH table, joints 1..6: ``T_i = Rz(theta_i + q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` (m, rad).

    ``theta`` are the joint offsets (zero in the nominal table).
    """

    theta: tuple[float, ...]
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]


#: The nominal UR5e table of Universal Robots.
NOMINAL_DH = DHParameters((0.0,) * N_JOINTS, DH_D, DH_A, DH_ALPHA)
#: Hardware limits of the UR5e: +-2 pi on every joint, 180 deg/s on every joint.
JOINT_LOWER: FloatArray = np.full(N_JOINTS, -2.0 * np.pi)
JOINT_UPPER: FloatArray = np.full(N_JOINTS, 2.0 * np.pi)
JOINT_SPEED_MAX: float = np.pi
# Shared as class attributes below: read-only so no caller can widen them.
JOINT_LOWER.setflags(write=False)
JOINT_UPPER.setflags(write=False)

#: Nominal camera mount in the flange frame (see the module docstring).
DEFAULT_HAND_EYE_TRANSLATION: tuple[float, float, float] = (0.0, 0.035, 0.1)

FLANGE_FRAME = "flange"
CAMERA_FRAME = "camera"

#: A rigid transform given as a ``pin.SE3``, a (4, 4) homogeneous matrix, or a
#: ``(translation (3,), rotation)`` pair with the rotation a (4,) quaternion
#: ``(w, x, y, z)`` or a (3, 3) rotation matrix.
TransformLike = pin.SE3 | ArrayLike | tuple[ArrayLike, ArrayLike]


class FrameState(NamedTuple):
    """Pose and Jacobian of one frame at one configuration.

    Attributes
    ----------
    position : (3,) array
        Frame origin in the world (base) frame, metres.
    rotation : (3, 3) array
        World-from-frame rotation ``R_WF``.
    jacobian : (6, 6) array
        Maps joint velocities to the frame twist ``[v; omega]``: ``v`` the
        velocity of the frame origin and ``omega`` the angular velocity, both
        in world coordinates (pinocchio ``LOCAL_WORLD_ALIGNED``).
    """

    position: FloatArray
    rotation: FloatArray
    jacobian: FloatArray


def as_se3(transform: TransformLike) -> pin.SE3:
    """Convert any accepted transform form to a ``pin.SE3``.

    Parameters
    ----------
    transform : pin.SE3, (4, 4) array, or (translation (3,), rotation) pair
        The rotation of a pair is a (4,) quaternion ``(w, x, y, z)`` (normalised
        here) or a (3, 3) rotation matrix.

    Returns
    -------
    pin.SE3
        A copy, so later changes to the argument do not reach the model.

    Raises
    ------
    ValueError
        On wrong shapes, non-finite values or a matrix that is not a rotation.
    """
    if isinstance(transform, pin.SE3):
        return pin.SE3(transform)
    if isinstance(transform, tuple) and len(transform) == 2:
        translation = np.asarray(transform[0], dtype=float)
        rotation = np.asarray(transform[1], dtype=float)
        if rotation.shape == (4,):
            rotation = quat_wxyz_to_matrix(rotation)
    else:
        matrix = np.asarray(transform, dtype=float)
        if matrix.shape != (4, 4) or not np.allclose(matrix[3], (0.0, 0.0, 0.0, 1.0)):
            raise ValueError(
                "transform must be a pin.SE3, a (4, 4) homogeneous matrix or a (translation, rotation) pair"
            )
        translation, rotation = matrix[:3, 3], matrix[:3, :3]
    if translation.shape != (3,) or rotation.shape != (3, 3):
        raise ValueError(
            f"translation must be (3,) and rotation (4,) or (3, 3), got {translation.shape} and {rotation.shape}"
        )
    if not (np.all(np.isfinite(translation)) and np.all(np.isfinite(rotation))):
        raise ValueError("transform must be finite")
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9) or np.linalg.det(rotation) < 0.0:
        raise ValueError("rotation matrix must be orthonormal with determinant +1")
    return pin.SE3(rotation, translation)


def default_hand_eye() -> pin.SE3:
    """Nominal flange-from-camera transform (module docstring), a fresh ``pin.SE3``."""
    return pin.SE3(np.eye(3), np.array(DEFAULT_HAND_EYE_TRANSLATION))


def dh_link_transform(joint: int, dh: DHParameters = NOMINAL_DH) -> pin.SE3:
    """Constant part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` of DH link ``joint`` (0-based)."""
    rotation = pin.utils.rotate("x", dh.alpha[joint])
    return pin.SE3(rotation, np.array([dh.a[joint], 0.0, dh.d[joint]]))


def dh_placements(dh: DHParameters = NOMINAL_DH) -> list[pin.SE3]:
    """The DH table as pinocchio placements: joints 1..6 in their parents, then the flange in joint 6.

    The DH product ``Rz(theta1 + q1) L1 Rz(theta2 + q2) L2 ... L6`` (``L_i``
    from :func:`dh_link_transform`) maps onto pinocchio's ``M_1 Rz(q1) M_2
    Rz(q2) ... M_flange`` with ``M_1 = Rz(theta1)``, ``M_i = L_{i-1}
    Rz(theta_i)`` and ``M_flange = L6``. A zero offset adds no factor, so the
    nominal table gives exactly the placements ``I, L1, ..., L6``.
    """
    placements = []
    previous = pin.SE3.Identity()
    for i in range(N_JOINTS):
        theta = dh.theta[i]
        placements.append(previous if theta == 0.0 else previous * pin.SE3(pin.utils.rotate("z", theta), np.zeros(3)))
        previous = dh_link_transform(i, dh)
    placements.append(previous)
    return placements


def joint_frames_at_zero(placements: list[pin.SE3]) -> list[pin.SE3]:
    """World placement of each joint frame at ``q = 0`` (``placements`` as from :func:`dh_placements`)."""
    frames = []
    world = pin.SE3.Identity()
    for placement in placements[:N_JOINTS]:
        world = world * placement
        frames.append(world)
    return frames


def slide_joints_home(placements: list[pin.SE3]) -> list[pin.SE3]:
    """Slide each joint frame along its axis to the point nearest the joint's nominal position (at ``q = 0``).

    Joint ``i`` moves by ``s_i`` along its own z (``M_i Tz(s_i)``) and its
    child's placement by ``-s_i`` (``Tz(-s_i) M_{i+1}``); ``Tz`` commutes with
    the joint's ``Rz(q_i)``, so every configuration keeps the flange where it
    was. A joint already at its nominal position (the nominal table) does not
    move.
    """
    nominal = joint_frames_at_zero(dh_placements(NOMINAL_DH))
    slid = list(placements)
    for i, (frame, home) in enumerate(zip(joint_frames_at_zero(placements), nominal, strict=True)):
        slide = float(frame.rotation[:, 2] @ (home.translation - frame.translation))
        if slide == 0.0:
            continue
        shift = pin.SE3(np.eye(3), np.array([0.0, 0.0, slide]))
        slid[i] = slid[i] * shift
        slid[i + 1] = shift.inverse() * slid[i + 1]
    return slid


def build_ur5e_model(hand_eye: TransformLike, dh: DHParameters = NOMINAL_DH) -> pin.Model:
    """Pinocchio model of the UR5e with ``flange`` and ``camera`` frames.

    Placements from :func:`dh_placements`; with a calibrated table the joints
    are slid home along their axes (:func:`slide_joints_home`).

    Parameters
    ----------
    hand_eye : TransformLike
        Flange-from-camera transform.
    dh : DHParameters, optional
        The arm's DH table; the nominal UR5e table by default.

    Returns
    -------
    pin.Model
        Six revolute-z joints with the UR5e position and speed limits.
    """
    placements = dh_placements(dh)
    if dh != NOMINAL_DH:
        placements = slide_joints_home(placements)
    model = pin.Model()
    model.name = "ur5e"
    parent = 0
    for i in range(N_JOINTS):
        parent = model.addJoint(parent, pin.JointModelRZ(), placements[i], f"joint{i + 1}")
    placement = placements[N_JOINTS]
    flange = model.addFrame(pin.Frame(FLANGE_FRAME, parent, placement, pin.FrameType.OP_FRAME))
    # Frame placements are relative to the parent joint, hence flange * hand_eye.
    model.addFrame(pin.Frame(CAMERA_FRAME, parent, flange, placement * as_se3(hand_eye), pin.FrameType.OP_FRAME))
    model.lowerPositionLimit = JOINT_LOWER.copy()
    model.upperPositionLimit = JOINT_UPPER.copy()
    model.velocityLimit = np.full(N_JOINTS, JOINT_SPEED_MAX)
    return model


class UR5eKinematics:
    """Camera and flange kinematics of a UR5e with an eye-in-hand camera.

    One instance owns one ``pin.Data`` that every call reuses, so an instance
    is cheap per cycle but not thread-safe: give each thread its own. The
    hand-eye transform is fixed at construction (build a new instance for a
    new calibration), so no cycle can see a half-updated mount.

    Parameters
    ----------
    hand_eye : TransformLike, optional
        Flange-from-camera transform; :func:`default_hand_eye` if omitted.
    dh : DHParameters, optional
        The arm's DH table (its factory calibration); the nominal UR5e table if omitted.
    """

    joint_lower: FloatArray = JOINT_LOWER
    joint_upper: FloatArray = JOINT_UPPER
    joint_speed_max: float = JOINT_SPEED_MAX

    def __init__(self, hand_eye: TransformLike | None = None, dh: DHParameters | None = None) -> None:
        self._dh = NOMINAL_DH if dh is None else DHParameters(*(tuple(float(v) for v in row) for row in dh))
        if any(len(row) != N_JOINTS for row in self._dh) or not np.all(np.isfinite(np.array(self._dh))):
            raise ValueError(f"a DH table has {N_JOINTS} finite values per parameter")
        self._model = build_ur5e_model(default_hand_eye() if hand_eye is None else hand_eye, self._dh)
        self._data = self._model.createData()
        self._flange_id = self._model.getFrameId(FLANGE_FRAME)
        self._camera_id = self._model.getFrameId(CAMERA_FRAME)

    @property
    def model(self) -> pin.Model:
        """The pinocchio model (treat as read-only)."""
        return self._model

    @property
    def dh(self) -> DHParameters:
        """The DH table of the model."""
        return self._dh

    @property
    def calibrated(self) -> bool:
        """Whether the model uses a DH table other than the nominal one."""
        return self._dh != NOMINAL_DH

    @property
    def hand_eye(self) -> pin.SE3:
        """Flange-from-camera transform, read back from the camera frame (a copy)."""
        flange = self._model.frames[self._flange_id].placement
        return flange.actInv(self._model.frames[self._camera_id].placement)

    def update(self, q: ArrayLike) -> FrameState:
        """Camera pose and Jacobian at ``q`` in one kinematics pass (the per-cycle call).

        Parameters
        ----------
        q : (6,) array
            Joint angles, radians.

        Returns
        -------
        FrameState
            Camera position (3,), rotation (3, 3) and world-aligned Jacobian (6, 6).
        """
        # computeFrameJacobian runs forwardKinematics and also refreshes
        # data.oMf[camera], so one call yields both pose and Jacobian.
        jacobian = pin.computeFrameJacobian(
            self._model, self._data, self._as_configuration(q), self._camera_id, pin.LOCAL_WORLD_ALIGNED
        )
        pose = self._data.oMf[self._camera_id]
        # Copies: the next call overwrites self._data in place.
        return FrameState(np.array(pose.translation), np.array(pose.rotation), jacobian)

    def camera_pose(self, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Camera position (3,) and world-from-camera rotation (3, 3) at ``q`` (6,)."""
        state = self.update(q)
        return state.position, state.rotation

    def camera_jacobian(self, q: ArrayLike) -> FloatArray:
        """Camera Jacobian (6, 6) at ``q`` (6,); see :class:`FrameState`."""
        return self.update(q).jacobian

    def flange_pose(self, q: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Flange position (3,) and world-from-flange rotation (3, 3) at ``q`` (6,)."""
        pin.forwardKinematics(self._model, self._data, self._as_configuration(q))
        pose = pin.updateFramePlacement(self._model, self._data, self._flange_id)
        return np.array(pose.translation), np.array(pose.rotation)

    def link_placements(self, q: ArrayLike) -> list[pin.SE3]:
        """Parent-from-child placements along the chain at ``q`` (6,): base -> joint1, joint1 -> joint2, ...,
        joint5 -> joint6, then joint6 -> flange (copies; compose them for world poses)."""
        pin.forwardKinematics(self._model, self._data, self._as_configuration(q))
        return [pin.SE3(self._data.liMi[j]) for j in range(1, self._model.njoints)] + [
            pin.SE3(self._model.frames[self._flange_id].placement)
        ]

    @staticmethod
    def _as_configuration(q: ArrayLike) -> FloatArray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"q must have shape ({N_JOINTS},), got {q.shape}")
        # A NaN from a bad joint reading would otherwise flow into the command.
        if not np.all(np.isfinite(q)):
            raise ValueError("q must be finite")
        return q
