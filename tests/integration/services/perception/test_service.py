"""The perception service in a thread against a real router: a missing model fails at start, the sim camera
against ground truth and following the robot."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from laif.common import keys
from laif.common.bus import Bus, QueryFailed, ZenohSettings
from laif.common.errors import ModelFileError
from laif.common.messages import (
    FingertipObservation,
    GroundTruthPoint,
    RepetitionEvent,
    ServiceStatus,
)
from laif.common.occlusion import Box, is_occluded
from laif.common.reference import DEFAULT_STARTS, PIVOT_M, ZED2_HD720
from laif.common.scene import Sphere, TablePath, ray_sphere_entry
from laif.common.service import run_service
from laif.services.perception.service import PerceptionService
from laif.services.perception.settings import PerceptionSettings
from support.robot import robot_state
from support.services import ServiceThread
from support.waiting import holds_throughout, wait_for


def test_service_with_a_missing_model_fails_at_start(tmp_path: Path, client_settings: ZenohSettings) -> None:
    video = tmp_path / "frames"
    video.mkdir()
    settings = PerceptionSettings(
        zenoh=client_settings,
        source={"type": "video", "path": str(video)},
        hand={"model_path": str(tmp_path / "missing.task")},
    )
    with pytest.raises(ModelFileError, match="perception.hand.model_path"):
        run_service(PerceptionService, settings, threading.Event())


# --- the simulated camera (its human and timing: tests/unit/services/perception/sources/test_sim.py) --------------------------------


def camera_pose() -> tuple[np.ndarray, np.ndarray]:
    """The camera's start pose of repetition 1."""
    return DEFAULT_STARTS[0].pose(np.array(PIVOT_M))


@pytest.mark.parametrize(("depth_sigma_m", "min_flagged"), [(0.015, 0.55), (0.0, 0.9)])
def test_sim_backend_matches_ground_truth_within_the_noise_and_flags_the_occluded_segment(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus], depth_sigma_m: float, min_flagged: float
) -> None:
    """The observations are the truth plus the configured noise; the hidden stretch carries the flag.

    The rule compares the depth read at the fingertip (here the sphere's
    surface, plus noise) with the box-centre depth (the sphere's front): along
    much of the hidden stretch the two differ by less than the depth noise,
    so with 15 mm noise about a third of the hidden frames escape the flag
    (they would on the real camera too); without depth noise almost none.
    """
    position, rotation = camera_pose()
    path = TablePath(duration_s=2.0)
    middle = path.position(np.array([1.0]))[0]
    sphere = Sphere(tuple(middle + 0.12 * (position - middle) / np.linalg.norm(position - middle)), 0.035)
    noise = {"sigma_u_px": 3.0, "sigma_v_px": 3.0, "sigma_depth_m": depth_sigma_m}
    settings = PerceptionSettings(
        cell="sim",
        zenoh=client_settings,
        camera="simcam",
        source={
            "type": "sim",
            "rate_hz": 150.0,
            "trigger": "loop",
            "rest_s": 0.3,
            "seed": 3,
            "noise": noise,
            "path": {"duration_s": 2.0},
            "occluder": {"centre_m": list(sphere.centre_m)},
            "static_camera": {"position_m": list(position)},
        },
    )
    bus = open_bus("sim")
    observations: list[FingertipObservation] = []
    truth: dict[int, GroundTruthPoint] = {}
    bus.subscribe(keys.FINGERTIP.key("sim", camera="simcam"), FingertipObservation, observations.append)
    bus.subscribe(
        keys.GROUND_TRUTH.key("sim", camera="simcam"), GroundTruthPoint, lambda g: truth.__setitem__(g.stamp_ns, g)
    )
    with ServiceThread(PerceptionService, settings) as service:
        assert wait_for(lambda: len(observations) >= 420, timeout_s=30.0), f"{len(observations)} observations"
        [status] = bus.query(keys.STATUS.key("sim", service="perception"), ServiceStatus)
    assert service.exit_code == 0
    assert status.details["frames"] >= 420 and status.details["frame_hz"] > 0
    assert status.details["source"]["occluder_centre_m"] == pytest.approx(list(sphere.centre_m))

    pairs = [(o, truth[o.stamp_ns]) for o in observations if o.stamp_ns in truth]
    assert len(pairs) >= 400
    stamps = [o.stamp_ns for o in observations]
    assert all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    intr = settings.intrinsics or ZED2_HD720
    lateral, depth_errors, holes, hidden_flags, visible_flags = [], [], 0, [], []
    for obs, gt in pairs:
        assert obs.hand_detected and obs.frame_id == "simcam_optical"  # the path stays in view
        true_c = rotation.T @ (np.asarray(gt.position_m) - position)
        distance = float(np.linalg.norm(true_c))
        hidden = ray_sphere_entry(position, rotation @ true_c / distance, sphere) < distance
        (hidden_flags if hidden else visible_flags).append(obs.occluded)
        # The flag is the shared rule applied to what was observed; only ever inside the sphere's box.
        [box] = obs.occluder_boxes
        u, v = obs.pixel_uv_px
        rule_box = Box(box.x_min_px, box.y_min_px, box.x_max_px, box.y_max_px, box.depth_m)
        assert obs.occluded is is_occluded(u, v, obs.depth_m, [rule_box])
        assert not obs.occluded or (box.x_min_px <= u <= box.x_max_px and box.y_min_px <= v <= box.y_max_px)
        if hidden:
            if obs.depth_m is not None:  # the erroneous segment: the depth reads the occluder, in front
                assert obs.depth_m < true_c[2] - 0.02
            continue
        true_uv = (intr.fx_px * true_c[0] / true_c[2] + intr.cx_px, intr.fy_px * true_c[1] / true_c[2] + intr.cy_px)
        lateral.append(np.subtract(obs.pixel_uv_px, true_uv))
        if obs.depth_m is None:
            holes += 1
            assert obs.point_camera_m is None and obs.ray_camera is not None
            continue
        depth_errors.append(obs.depth_m - true_c[2])
        # The point is the back-projection of what was seen (and recovers the truth within the noise).
        point = np.asarray(obs.point_camera_m)
        assert point[2] == pytest.approx(obs.depth_m)
        assert np.linalg.norm(point - true_c) < 6 * (depth_sigma_m + 3.0 / intr.fx_px * true_c[2]) + 1e-3
    lateral_px = np.array(lateral)
    depth_m = np.array(depth_errors)
    visible = len(lateral)
    assert visible > 300 and len(hidden_flags) > 10
    # Pixel noise 3 px and the depth noise: unbiased, with the configured spread.
    assert np.abs(lateral_px.mean(axis=0)).max() < 0.6
    assert lateral_px.std(axis=0) == pytest.approx([3.0, 3.0], rel=0.2)
    assert np.abs(depth_m.mean()) <= depth_sigma_m / 4 + 1e-9
    assert depth_m.std() == pytest.approx(depth_sigma_m, rel=0.2, abs=1e-9)
    assert np.abs(lateral_px).max() < 6 * 3.0 and np.abs(depth_m).max() <= 6 * depth_sigma_m + 1e-9
    assert 0.01 < holes / visible < 0.12  # NaN spikes at 5 %: reported as missing
    # The occluded segment carries the flag; the rest of the path never does.
    assert np.mean(hidden_flags) >= min_flagged, f"{np.mean(hidden_flags):.2f} of the hidden frames flagged"
    assert np.mean(visible_flags) < 0.05, f"{np.mean(visible_flags):.2f} of the visible frames flagged"


def _status_answers(bus: Bus, cell: str) -> bool:
    try:
        bus.query(keys.STATUS.key(cell, service="perception"), ServiceStatus, timeout_s=0.5)
    except QueryFailed:
        return False
    return True


def test_sim_camera_follows_the_robot_state_and_repetition_events(
    client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> None:
    settings = PerceptionSettings(
        cell="simrs", zenoh=client_settings, source={"type": "sim", "rate_hz": 100.0, "depth_hole_probability": 0.0}
    )
    bus = open_bus("simrs")
    observations: list[FingertipObservation] = []
    truth: list[GroundTruthPoint] = []
    bus.subscribe(keys.FINGERTIP.key("simrs", camera="cam0"), FingertipObservation, observations.append)
    bus.subscribe(keys.GROUND_TRUTH.key("simrs", camera="cam0"), GroundTruthPoint, truth.append)
    state_pub = bus.publisher(keys.ROBOT_STATE.key("simrs"))
    event_pub = bus.publisher(keys.REPETITION_EVENT.key("simrs"))
    position, rotation = camera_pose()
    state = robot_state(time.time_ns(), position, rotation)
    with ServiceThread(PerceptionService, settings) as service:
        # The service runs, but sends no frames without a camera pose; then frames from the robot state's pose.
        assert wait_for(lambda: _status_answers(bus, "simrs"))
        assert holds_throughout(lambda: observations == [], 0.3)
        assert wait_for(lambda: (state_pub.put(state), len(observations) > 10)[1])
        assert {g.repetition for g in truth} == {0}
        assert wait_for(
            lambda: (
                event_pub.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="s", repetition=2, event="started")),
                bool(truth) and truth[-1].repetition == 2,
            )[1]
        )
        assert wait_for(lambda: truth[-1].t_s > 0.2)
    assert service.exit_code == 0
    first = observations[0]
    g = next(g for g in truth if g.stamp_ns == first.stamp_ns)
    true_c = rotation.T @ (np.asarray(g.position_m) - position)
    assert np.asarray(first.point_camera_m) == pytest.approx(true_c, abs=0.1)
