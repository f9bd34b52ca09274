"""The robot poses of a hand-eye calibration: the camera on a spherical cap over the board, looking at it.

AX = XB is solved well when the flange turns a lot, about several axes, and
moves little between the turns. The plan puts the camera at ``distance_m``
from the board's centre on a cap of half-angle ``cap_deg`` about the board's
normal (a Fibonacci spiral: evenly spread), looking at the centre, each view
turned about the optical axis by up to ``roll_deg`` (alternating), visits
them nearest first from the start configuration, and finds the joints of each
by inverse kinematics (damped least squares on the bridge's own UR5e model,
seeded with the previous pose's joints, so the robot moves little from pose
to pose). A pose
that is out of reach, outside the joint limits or below the camera's minimum
height is left out and listed with the reason.

The camera's poses are planned with a nominal hand-eye (the settings'
``[hand_eye]``): only roughly right, which is all the plan needs. The
joints of a pair go through the bridge's kinematics (its ``[kinematics]``
calibration when it has one): the hand-eye found is the one that is right
for the model the bridge computes the camera pose with.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field

from laif.calibration import transforms as tf
from laif.calibration.transforms import Transform
from laif.common.geometry import so3_log
from laif.common.reference import MIN_CAMERA_HEIGHT_M, PIVOT_M
from laif.services.robot_bridge.kinematics import JOINT_LOWER, JOINT_UPPER, UR5eKinematics


class PlanSettings(BaseModel):
    """Where the board is (robot base frame) and how the camera circles it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    board_centre_m: tuple[float, float, float] = PIVOT_M
    board_normal: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 1.0), description="Towards the camera side of the board."
    )
    distance_m: float = Field(default=0.4, gt=0.1, le=1.5)
    cap_deg: float = Field(default=30.0, ge=5.0, le=70.0)
    roll_deg: float = Field(default=30.0, ge=0.0, le=90.0)
    poses: int = Field(default=12, ge=3, le=100)
    min_camera_height_m: float = MIN_CAMERA_HEIGHT_M
    joint_margin_rad: float = 0.05


class PlannedPose(BaseModel):
    """One pose of the plan: the joints, and the camera pose they give (base frame)."""

    model_config = ConfigDict(frozen=True)

    index: int
    joints_rad: tuple[float, float, float, float, float, float]
    camera_translation_m: tuple[float, float, float]
    camera_quat_wxyz: tuple[float, float, float, float]


class Plan(BaseModel):
    """The reachable poses in order, and the ones left out with the reason."""

    model_config = ConfigDict(frozen=True)

    settings: PlanSettings
    poses: list[PlannedPose]
    left_out: list[str]


def cap_camera_poses(settings: PlanSettings) -> list[Transform]:
    """Base-from-camera poses on the cap, in spiral order, each looking at the board's centre."""
    centre = np.asarray(settings.board_centre_m, dtype=float)
    normal = np.asarray(settings.board_normal, dtype=float)
    normal /= np.linalg.norm(normal)
    # An orthonormal frame (e1, e2, normal) of the board's side.
    e1 = np.cross(normal, [0.0, 1.0, 0.0] if abs(normal[0]) > 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    cap = np.radians(settings.cap_deg)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    poses = []
    for i in range(settings.poses):
        # Area-uniform on the cap: cos(polar) uniform in [cos(cap), 1], the first pose on the axis.
        fraction = i / max(settings.poses - 1, 1)
        polar = np.arccos(1.0 - fraction * (1.0 - np.cos(cap)))
        azimuth = i * golden
        direction = np.cos(polar) * normal + np.sin(polar) * (np.cos(azimuth) * e1 + np.sin(azimuth) * e2)
        eye = centre + settings.distance_m * direction
        roll = np.radians(settings.roll_deg) * (1.0 if i % 2 else -1.0) * (0.5 + 0.5 * fraction)
        # "Up" in the image away from the robot base, so the image is upright as seen from the base.
        up = eye - np.array([0.0, 0.0, eye[2]])
        up = up if np.linalg.norm(up) > 1e-6 else e1
        poses.append(tf.look_at(eye, centre, up=up, roll_rad=roll))
    return poses


def nearest_first(poses: Sequence[Transform], start: Transform, metres_per_rad: float = 0.1) -> list[int]:
    """The indices of ``poses`` in a greedy nearest-neighbour tour from ``start`` (distance + angle)."""
    left = list(range(len(poses)))
    order: list[int] = []
    here = start
    while left:

        def cost(i: int, here: Transform = here) -> float:
            distance, angle_deg = tf.difference(here, poses[i])
            return distance + metres_per_rad * np.radians(angle_deg)

        nearest = min(left, key=cost)
        order.append(nearest)
        left.remove(nearest)
        here = poses[nearest]
    return order


def inverse_kinematics(
    kinematics: UR5eKinematics,
    target: Transform,
    seed: ArrayLike,
    iterations: int = 300,
    tolerance_m: float = 1e-6,
    tolerance_rad: float = 1e-6,
) -> NDArray[np.float64] | None:
    """Joints that put the model's camera frame at ``target`` (base from camera), from ``seed``; None if not."""
    q = np.asarray(seed, dtype=float).copy()
    damping = 1e-2
    for _ in range(iterations):
        state = kinematics.update(q)
        error = np.concatenate([target[:3, 3] - state.position, so3_log(target[:3, :3] @ state.rotation.T)])
        if np.linalg.norm(error[:3]) < tolerance_m and np.linalg.norm(error[3:]) < tolerance_rad:
            return q
        jacobian = state.jacobian
        step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping**2 * np.eye(6), error)
        # At most 0.2 rad per joint per iteration: the linearisation holds, and the solution stays on the seed's
        # branch (elbow, wrist) instead of jumping to another.
        q += step * min(1.0, 0.2 / max(np.max(np.abs(step)), 1e-12))
    return None


def plan(settings: PlanSettings, start_joints: Sequence[float], kinematics: UR5eKinematics | Transform) -> Plan:
    """The plan's joints from ``start_joints`` (the bridge's start configuration).

    ``kinematics`` is the bridge's (its DH table and the nominal hand-eye), or
    only the nominal hand-eye (with the nominal DH table).
    """
    if not isinstance(kinematics, UR5eKinematics):
        kinematics = UR5eKinematics(kinematics)
    start = np.asarray(start_joints, dtype=float)
    seed = start
    poses: list[PlannedPose] = []
    left_out: list[str] = []
    lower = JOINT_LOWER + settings.joint_margin_rad
    upper = JOINT_UPPER - settings.joint_margin_rad
    targets = cap_camera_poses(settings)
    position, rotation = kinematics.camera_pose(seed)
    for index in nearest_first(targets, tf.make(rotation, position)):
        target = targets[index]
        if target[2, 3] < settings.min_camera_height_m:
            left_out.append(f"pose {index}: camera {target[2, 3]:.3f} m high, below {settings.min_camera_height_m} m")
            continue
        q = inverse_kinematics(kinematics, target, seed)
        if q is None:  # from the previous pose's branch it may be out of reach, from the start not
            q = inverse_kinematics(kinematics, target, start)
        if q is None:
            where = np.round(target[:3, 3], 3).tolist()
            axis = float(np.linalg.norm(target[:2, 3]))
            hint = (
                f", {axis:.2f} m from the base's axis: put the board further from the robot"
                if axis < 0.25
                else ": use a smaller cap or distance"
            )
            left_out.append(f"pose {index}: camera at {where} has no joint solution{hint}")
            continue
        if np.any(q < lower) or np.any(q > upper):
            left_out.append(f"pose {index}: outside the joint limits (q = {np.round(q, 3).tolist()})")
            continue
        seed = q
        translation, quat = tf.to_quat(target)
        poses.append(
            PlannedPose(
                index=index,
                joints_rad=tuple(float(v) for v in q),
                camera_translation_m=tuple(translation),
                camera_quat_wxyz=tuple(quat),
            )
        )
    return Plan(settings=settings, poses=poses, left_out=left_out)


def flange_pose(kinematics: UR5eKinematics, joints: Sequence[float]) -> Transform:
    """Base from flange at ``joints``, by the bridge's forward kinematics."""
    position, rotation = kinematics.flange_pose(np.asarray(joints, dtype=float))
    return tf.make(rotation, position)
