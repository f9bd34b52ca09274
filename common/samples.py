"""Representative instances of every message: what the message benchmarks time and the tests round-trip."""

from __future__ import annotations

import time

from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    CompressedImage,
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    Message,
    ModelIndex,
    ModelRecord,
    ModelSummary,
    OccluderBox,
    RepetitionCommand,
    RepetitionEvent,
    RepetitionStats,
    RobotCommand,
    RobotState,
    ServiceStatus,
)
from laif.common.reference import PIVOT_M, REFERENCE_STARTS, ZED2_HD720

COVARIANCE = ((4e-4, 1e-5, 2e-5), (1e-5, 3e-4, -1e-5), (2e-5, -1e-5, 9e-2))
STATS = RepetitionStats(ticks=4000, measured_ticks=3900, duration_s=8.0, mean_det_P=2.5e-9, max_det_P=1e-7)


def sample_messages(covariance_ticks: int = 4000) -> dict[str, Message]:
    """One realistic instance of each message type, keyed by class name."""
    now = time.time_ns()
    samples: list[Message] = [
        FingertipObservation(
            stamp_ns=now,
            frame_id="cam0_optical",
            camera="cam0",
            seq=42,
            hand_detected=True,
            hand_score=0.97,
            handedness="right",
            pixel_uv_px=(640.5, 360.25),
            depth_m=0.612,
            ray_camera=(0.0131, -0.0362, 0.99926),
            point_camera_m=(0.008, -0.0222, 0.612),
            occluded=False,
            occluder_boxes=[
                OccluderBox(
                    x_min_px=500, y_min_px=300, x_max_px=580, y_max_px=380, class_name="apple", score=0.81, depth_m=0.55
                )
            ],
            occluder_age_s=0.04,
            intrinsics=ZED2_HD720,
        ),
        GroundTruthPoint(stamp_ns=now, frame_id="base", position_m=PIVOT_M, repetition=1, t_s=1.25),
        RobotState(
            stamp_ns=now,
            frame_id="base",
            joint_positions_rad=REFERENCE_STARTS[0],
            joint_velocities_rad_s=(0.01, -0.02, 0.03, 0.0, 0.05, -0.01),
            camera_position_m=(0.42, 0.18, 0.55),
            camera_quat_wxyz=(0.7071068, 0.7071068, 0.0, 0.0),
            mode="running",
        ),
        CameraTwistCommand(
            stamp_ns=now,
            frame_id="base",
            linear_m_s=(0.01, -0.02, 0.0),
            angular_rad_s=(0.0, 0.05, -0.1),
            source_stamp_ns=now - 1_000_000,
        ),
        FusionEstimate(
            stamp_ns=now,
            frame_id="base",
            skill="table_curve",
            repetition=2,
            tick=1234,
            t_s=2.468,
            position_m=(0.3, 0.12, 0.01),
            covariance_m2=COVARIANCE,
            prediction_m=(0.301, 0.119, 0.012),
            model_covariance_m2=COVARIANCE,
            measurements=1,
        ),
        RepetitionEvent(stamp_ns=now, skill="table_curve", repetition=2, event="trained", stats=STATS),
        RepetitionCommand(stamp_ns=now, action="start", skill="table_curve"),
        RobotCommand(stamp_ns=now, action="move_to", joint_positions_rad=REFERENCE_STARTS[1]),
        CommandReply(stamp_ns=now, ok=True, message="started repetition 2"),
        ModelIndex(
            stamp_ns=now, entries=[ModelSummary(skill="table_curve", repetition=r, stats=STATS) for r in (1, 2)]
        ),
        ServiceStatus(
            stamp_ns=now,
            service="fusion",
            version="0.1.0",
            state="running",
            uptime_s=12.5,
            counters={"received": 1000, "invalid": 2, "published": 998},
            settings={"cell": "default"},
        ),
        ModelRecord(
            stamp_ns=now,
            frame_id="base",
            skill="table_curve",
            repetition=1,
            dmp={"schema": "laif.dmp", "version": 1},
            covariance_dt_s=0.002,
            covariances_m2=[COVARIANCE] * covariance_ticks,
            stats=STATS,
        ),
        CompressedImage.from_bytes(now, b"\xff\xd8\xff\xe0 preview \xff\xd9", frame_id="cam0_optical", camera="cam0"),
    ]
    return {type(m).__name__: m for m in samples}
