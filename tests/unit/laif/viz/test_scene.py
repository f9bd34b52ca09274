"""The Foxglove scene (laif.viz.scene): ellipsoids, the robot's frames and links, metrics, rates, the image.

Every Foxglove message is decoded from its bytes with the protobuf schema its channel carries
(tests/support/foxglove_decode.py), the way Foxglove reads it; kinematics are the real pinocchio model.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from laif.common.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix
from laif.common.messages import CompressedImage, FusionEstimate, GroundTruthPoint, OccluderBox, RobotState
from laif.common.scene import Sphere, sphere_box
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.viz import topics
from laif.viz.scene import (
    Scene,
    SceneSettings,
    VizMessage,
    camera_calibration,
    ellipsoid_axes,
    image_width,
    occluder_sphere,
    schema_of,
)
from support.foxglove_decode import decode
from support.session import INTRINSICS, make_log, session_messages

STAMP = 1_800_000_000_000_000_000


def decoded(message: VizMessage) -> dict:
    schema = schema_of(message.topic)
    return decode(schema.name, schema.data, message.data)


def matrix(pose: dict) -> np.ndarray:
    """A decoded Foxglove pose or transform as a 4x4 matrix."""
    position = pose.get("position", pose.get("translation"))
    q = pose.get("orientation", pose.get("rotation"))
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(np.array([q["w"], q["x"], q["y"], q["z"]]))
    T[:3, 3] = [position["x"], position["y"], position["z"]]
    return T


def state_at(q: np.ndarray, kinematics: UR5eKinematics, stamp_ns: int = STAMP) -> RobotState:
    position, rotation = kinematics.camera_pose(q)
    return RobotState(
        stamp_ns=stamp_ns,
        joint_positions_rad=tuple(q),
        joint_velocities_rad_s=(0.0,) * 6,
        camera_position_m=tuple(position),
        camera_quat_wxyz=tuple(matrix_to_quat_wxyz(rotation)),
        mode="running",
    )


def world_poses(kinematics: UR5eKinematics, q: np.ndarray) -> list[np.ndarray]:
    """World-from-joint (4, 4) of joints 1..6, then of the flange, from pinocchio's own forward kinematics."""
    model = kinematics.model
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return [data.oMi[j].homogeneous for j in range(1, model.njoints)] + [
        data.oMf[model.getFrameId("flange")].homogeneous
    ]


spd = arrays(np.float64, (3, 3), elements=st.floats(-1.0, 1.0)).map(lambda a: a @ a.T + 1e-4 * np.eye(3))


@settings(max_examples=200, deadline=None)
@given(spd, st.floats(0.5, 4.0))
def test_an_ellipsoid_is_the_covariance_at_sigma_scale(covariance: np.ndarray, sigma: float) -> None:
    rotation, diameters = ellipsoid_axes(covariance, sigma, max_length_m=1e9)
    assert np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9) and np.linalg.det(rotation) == pytest.approx(1.0)
    radii = diameters / 2.0
    # The surface x^T C^-1 x = sigma^2: C = R diag((r / sigma)^2) R^T.
    assert np.allclose(rotation @ np.diag((radii / sigma) ** 2) @ rotation.T, covariance, atol=1e-9)


def test_a_huge_ellipsoid_is_clipped_on_its_long_axes_only() -> None:
    covariance = np.diag([1e4, 4e-6, 1e-6])  # repetition 1's Q along x, a fused P across
    _, diameters = ellipsoid_axes(covariance, 2.0, max_length_m=0.5)
    assert sorted(diameters) == pytest.approx([4e-3, 8e-3, 0.5])


@pytest.mark.parametrize("seed", range(4))
def test_the_transform_chain_puts_the_flange_and_the_camera_where_the_kinematics_say(seed: int) -> None:
    kinematics = UR5eKinematics()
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, 6)
    state = state_at(q, kinematics)
    out = [m for m in Scene().on_robot_state(state) if m.topic is topics.TRANSFORMS]
    transforms = decoded(out[0])["transforms"]
    world = {"base": np.eye(4)}
    for t in transforms:  # parents come first: a chain
        world[t["child_frame_id"]] = world[t["parent_frame_id"]] @ matrix(t)
    flange_position, flange_rotation = kinematics.flange_pose(q)
    assert np.allclose(world["tool0"][:3, 3], flange_position, atol=1e-9)
    assert np.allclose(world["tool0"][:3, :3], flange_rotation, atol=1e-9)
    camera_position, camera_rotation = kinematics.camera_pose(q)
    assert np.allclose(world["camera"][:3, 3], camera_position, atol=1e-9)
    assert np.allclose(world["camera"][:3, :3], camera_rotation, atol=1e-9)
    # strict=False: world_poses ends with the flange's, checked above as tool0.
    for joint, pose in zip([f"joint{i}" for i in range(1, 7)], world_poses(kinematics, q), strict=False):
        assert np.allclose(world[joint], pose, atol=1e-9)


def test_each_link_is_drawn_from_its_joint_to_the_next() -> None:
    kinematics = UR5eKinematics()
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.57, 0.2])
    scene = Scene()
    robot = [m for m in scene.on_robot_state(state_at(q, kinematics)) if m.topic is topics.ROBOT][0]
    poses = world_poses(kinematics, q)  # joint1..6, then the flange
    entities = decoded(robot)["entities"]
    assert [e["frame_id"] for e in entities] == [f"joint{i}" for i in range(1, 7)]
    assert all(e["frame_locked"] for e in entities)  # they move with their links
    for index, entity in enumerate(entities):
        cylinder = entity["cylinders"][0]
        T = poses[index] @ matrix(cylinder["pose"])
        half = 0.5 * cylinder["size"]["z"] * T[:3, 2]
        assert np.allclose(T[:3, 3] - half, poses[index][:3, 3], atol=1e-6)  # starts at its joint
        assert np.allclose(T[:3, 3] + half, poses[index + 1][:3, 3], atol=1e-6)  # ends at the next


def estimate(stamp_ns: int, position: np.ndarray, P: np.ndarray, tick: int = 0) -> FusionEstimate:
    return FusionEstimate(
        stamp_ns=stamp_ns,
        frame_id="base",
        skill="s",
        repetition=2,
        tick=tick,
        t_s=tick * 0.02,
        position_m=tuple(position),
        covariance_m2=P.tolist(),
        prediction_m=tuple(position),
        model_covariance_m2=(2 * P).tolist(),
        measurements=1,
    )


def test_the_nees_of_estimates_drawn_with_covariance_p_averages_three() -> None:
    """Monte Carlo: (p* - truth)^T P^-1 (p* - truth) is chi-square with 3 degrees of freedom."""
    rng = np.random.default_rng(7)
    A = rng.normal(size=(3, 3))
    P = 1e-6 * (A @ A.T + 0.1 * np.eye(3))
    truth = np.array([0.4, 0.1, 0.02])
    scene = Scene()
    nees, errors = [], []
    for k in range(4000):
        stamp = STAMP + k * 20_000_000
        scene.on_ground_truth(GroundTruthPoint(stamp_ns=stamp, position_m=tuple(truth), repetition=2, t_s=0.0))
        p = truth + np.linalg.cholesky(P) @ rng.normal(size=3)
        metrics = scene.metrics(estimate(stamp, p, P, k), p, P, 2 * P)
        nees.append(metrics.nees)
        errors.append(metrics.error_m)
        assert metrics.error_m == pytest.approx(np.linalg.norm(p - truth))
    assert np.mean(nees) == pytest.approx(3.0, abs=0.15)  # the mean's standard error is sqrt(6 / 4000) = 0.04
    assert metrics.log_det_p == pytest.approx(np.log(np.linalg.det(P)))
    assert metrics.log_det_q == pytest.approx(np.log(np.linalg.det(2 * P)))
    assert metrics.det_p_m6 == pytest.approx(np.linalg.det(P))


def test_without_a_ground_truth_there_is_no_error_and_no_nees() -> None:
    P = 1e-6 * np.eye(3)
    out = Scene().on_estimate(estimate(STAMP, np.zeros(3), P))
    metrics = [m for m in out if m.topic is topics.METRICS][0]
    import json

    values = json.loads(metrics.data)
    assert values["error_m"] is None and values["nees"] is None and values["log_det_p"] == pytest.approx(np.log(1e-18))


def test_the_channels_keep_their_rates_on_the_data_clock() -> None:
    kinematics = UR5eKinematics()
    scene = Scene(SceneSettings(transforms_hz=30.0, robot_period_s=1.0))
    q = np.zeros(6)
    counts = {topics.TRANSFORMS: 0, topics.ROBOT: 0}
    for k in range(1000):  # 2 s of robot states at 500 Hz
        for message in scene.on_robot_state(state_at(q, kinematics, STAMP + k * 2_000_000)):
            counts[message.topic] += 1
    assert counts[topics.TRANSFORMS] == pytest.approx(60, abs=1) and counts[topics.ROBOT] == 2
    # A replay starting over (stamps going back) is drawn at once.
    assert any(m.topic is topics.TRANSFORMS for m in scene.on_robot_state(state_at(q, kinematics, STAMP)))


def test_a_whole_session_draws_every_channel_and_the_model_path_of_the_next_repetition() -> None:
    logs = [make_log(1, np.eye(3) / 3, 1e4 * np.eye(3)), make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3)]
    scene = Scene()
    out: list[VizMessage] = []
    for _key, message, _kind in session_messages(logs):
        out += scene.on_message(message)
    drawn = {m.topic for m in out}
    assert drawn == set(topics.VIZ_TOPICS) - {topics.IMAGE}  # the synthetic session has no preview
    paths = [decoded(m) for m in out if m.topic is topics.PATHS]
    ids = [{e["id"] for e in p["entities"]} for p in paths]
    assert not any("model" in i for i in ids[: len(ids) // 3])  # repetition 1: no model yet
    assert {"model", "fused/2", "truth/2"} <= ids[-1]
    model = next(e for e in paths[-1]["entities"] if e["id"] == "model")["lines"][0]["points"]
    # The model path is the DMP of repetition 1 rolled out: it follows repetition 1's fused path.
    fused_1 = np.array([e.position_m for e in logs[0].estimates])
    points = np.array([[p["x"], p["y"], p["z"]] for p in model])
    assert np.max(np.min(np.linalg.norm(points[:, None] - fused_1[None], axis=2), axis=1)) < 0.02
    ellipsoids = [decoded(m) for m in out if m.topic is topics.ELLIPSOIDS][-1]
    P = next(e for e in ellipsoids["entities"] if e["id"] == "P")["spheres"][0]["size"]
    assert sorted(P.values()) == pytest.approx([2 * 2 * np.sqrt(1e-5)] * 3)  # 2 sigma, diameters
    events = [decoded(m)["message"] for m in out if m.topic is topics.EVENTS]
    assert events[:3] == [
        "table_curve repetition 1 started",
        "table_curve repetition 1 stopped",
        "table_curve repetition 1 trained",
    ]


def test_the_frustum_is_scaled_to_the_preview_image() -> None:
    cv2 = pytest.importorskip("cv2")
    image = np.zeros((240, 320, 3), np.uint8)
    jpeg, png = cv2.imencode(".jpg", image)[1].tobytes(), cv2.imencode(".png", image)[1].tobytes()
    assert image_width(jpeg, "jpeg") == 320 and image_width(png, "png") == 320 and image_width(b"xx", "jpeg") is None
    scene = Scene()
    scene.on_preview(CompressedImage.from_bytes(STAMP, jpeg))
    observation = make_log(1, np.eye(3), np.eye(3)).observations[0]
    out = [m for m in scene.on_observation(observation) if m.topic is topics.CALIBRATION][0]
    calibration = decoded(out)
    assert (calibration["width"], calibration["height"]) == (320, 240)  # the 640 x 480 intrinsics, halved
    assert calibration["K"] == pytest.approx(
        [INTRINSICS.fx_px / 2, 0, INTRINSICS.cx_px / 2, 0, INTRINSICS.fy_px / 2, INTRINSICS.cy_px / 2, 0, 0, 1]
    )
    unscaled = decoded(VizMessage(topics.CALIBRATION, camera_calibration(observation).encode(), STAMP))
    assert unscaled["width"] == INTRINSICS.width_px


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.15, 0.15), st.floats(-0.1, 0.1), st.floats(0.25, 1.2), st.floats(0.01, 0.08))
def test_an_occluder_is_the_sphere_whose_silhouette_and_depth_the_detector_reports(
    x: float, y: float, z: float, radius: float
) -> None:
    """The inverse of the simulated detector's box (laif.common.scene.sphere_box): centre and radius back."""
    sphere = Sphere(centre_m=(x, y, z), radius_m=radius)
    box = sphere_box(sphere, np.zeros(3), np.eye(3), INTRINSICS)
    assume(box is not None and box.depth_m > 0)
    detected = OccluderBox(
        x_min_px=box.x_min,
        y_min_px=box.y_min,
        x_max_px=box.x_max,
        y_max_px=box.y_max,
        class_name="apple",
        score=0.9,
        depth_m=box.depth_m,
    )
    centre, estimated_radius = occluder_sphere(detected, INTRINSICS)
    assert np.allclose(centre, (x, y, z), atol=1e-9) and estimated_radius == pytest.approx(radius, abs=1e-9)
