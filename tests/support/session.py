"""A synthetic session: repetition logs with estimates, truth, observations, robot states and the trained record.

Used by the figures' tests (laif.demo.figures) and the live view's (laif.viz), which need a whole session's
messages without running the demo.
"""

from __future__ import annotations

import numpy as np

from laif.common import keys
from laif.common.dmp import DMP
from laif.common.geometry import look_at_rotation, matrix_to_quat_wxyz
from laif.common.messages import (
    CameraIntrinsics,
    CompressedImage,
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    Message,
    ModelRecord,
    OccluderBox,
    RepetitionEvent,
    RepetitionStats,
    RobotState,
)
from laif.demo.analysis import RepetitionLog

DT = 0.02
TICKS = 100
START_NS = 1_800_000_000_000_000_000
INTRINSICS = CameraIntrinsics(fx_px=600.0, fy_px=600.0, cx_px=320.0, cy_px=240.0, width_px=640, height_px=480)
OCCLUDER = (0.45, 0.15, 0.05)


def curve(t: np.ndarray) -> np.ndarray:
    """A table stroke of about 0.3 m."""
    return np.stack([0.3 + 0.15 * np.sin(1.5 * t), 0.1 + 0.05 * t, 0.02 + 0.005 * np.cos(t)], axis=1)


def camera_quat(camera: np.ndarray, target: np.ndarray) -> tuple[float, float, float, float]:
    """The camera at ``camera`` looking at ``target``."""
    return tuple(float(c) for c in matrix_to_quat_wxyz(look_at_rotation(camera, target)))  # type: ignore[return-value]


def make_log(
    repetition: int, P_m2: np.ndarray, Q_m2: np.ndarray, truth: bool = True, occluded: slice | None = None
) -> RepetitionLog:
    """One repetition of TICKS ticks: live estimates with P and Q, optional truth, observations (occluded in
    ``occluded``), robot states with a turning camera and the trained record."""
    start = START_NS + repetition * 10**10
    t = np.arange(TICKS) * DT
    stamps = start + (t * 1e9).astype(np.int64)
    path = curve(t)
    rng = np.random.default_rng(repetition)
    fused = path + rng.normal(scale=2e-3, size=path.shape)
    log = RepetitionLog(repetition, start, int(stamps[-1]))
    log.estimates = [
        FusionEstimate(
            stamp_ns=int(s),
            frame_id="base",
            skill="table_curve",
            repetition=repetition,
            tick=k,
            t_s=float(t[k]),
            position_m=tuple(fused[k]),
            covariance_m2=P_m2.tolist(),
            prediction_m=tuple(path[k]),
            model_covariance_m2=Q_m2.tolist(),
            measurements=1,
            phase_s=float(t[k]),
        )
        for k, s in enumerate(stamps)
    ]
    if truth:
        log.truth = [
            GroundTruthPoint(
                stamp_ns=int(s),
                position_m=tuple(path[k]),
                repetition=repetition,
                t_s=float(t[k]),
                reference_time_s=float(t[k]),
            )
            for k, s in enumerate(stamps)
        ]
    hidden = set(range(TICKS)[occluded]) if occluded is not None else set()
    log.observations = [
        FingertipObservation(stamp_ns=int(s), seq=k, hand_detected=True, occluded=k in hidden, intrinsics=INTRINSICS)
        for k, s in enumerate(stamps)
    ]
    camera = np.stack([0.3 + 0.05 * repetition * t, -0.2 + 0.03 * (repetition - 1) * t, 0.5 - 0.02 * t], axis=1)
    log.states = [
        RobotState(
            stamp_ns=int(s),
            joint_positions_rad=(0.0,) * 6,
            joint_velocities_rad_s=(0.0,) * 6,
            camera_position_m=tuple(camera[k]),
            camera_quat_wxyz=camera_quat(camera[k], path[k]),
            mode="running",
        )
        for k, s in enumerate(stamps)
    ]
    dmp = DMP.fit(t, fused)
    covariances = np.repeat(P_m2[None] * (1.0 + 0.5 * np.sin(t))[:, None, None], TICKS, axis=0)[:TICKS]
    dets = np.linalg.det(covariances)
    stats = RepetitionStats(
        ticks=TICKS,
        measured_ticks=TICKS,
        duration_s=float(t[-1]),
        mean_det_P=float(dets.mean()),
        max_det_P=float(dets.max()),
    )
    log.record = ModelRecord(
        stamp_ns=int(stamps[-1]),
        frame_id="base",
        skill="table_curve",
        repetition=repetition,
        dmp=dmp.to_record(),
        covariance_dt_s=DT,
        covariances_m2=covariances.tolist(),
        fit_residual_m=dmp.residual(t, fused).tolist(),
        stats=stats,
    )
    return log


def occlusion_run() -> list[RepetitionLog]:
    """Repetition 1: P of trace 1 m^2 and Q = 1e4 I, occluded in the middle; 2: small P and Q of trace 1 m^2;
    3: no ground truth (a real camera)."""
    return [
        make_log(1, np.eye(3) / 3, 1e4 * np.eye(3), occluded=slice(40, 60)),
        make_log(2, 1e-5 * np.eye(3), np.eye(3) / 3),
        make_log(3, 1e-6 * np.eye(3), 2e-6 * np.eye(3), truth=False),
    ]


def session_messages(
    logs: list[RepetitionLog], cell: str = "test", camera: str = "cam0", preview: bool = False
) -> list[tuple[str, Message, str]]:
    """The messages of a session in stamp order, as a recording holds them: ``(key, message, kind)``.

    Each repetition is framed by its ``started``, ``stopped`` and ``trained`` events; the trained record
    follows as the model store's reply (kind ``reply``), as the recorder fetches it. The observations get a
    camera-frame point at 0.4 m and, every tenth, an occluder box with a depth. ``preview``: a JPEG preview
    (160 x 120, OpenCV) every 0.5 s of each repetition.
    """
    stream: list[tuple[int, int, str, Message, str]] = []
    order = 0

    def add(key: str, message: Message, kind: str = "publish") -> None:
        nonlocal order
        stream.append((message.stamp_ns, order, key, message, kind))
        order += 1

    for log in logs:
        skill = log.estimates[0].skill if log.estimates else "table_curve"
        add(
            keys.REPETITION_EVENT.key(cell),
            RepetitionEvent(stamp_ns=log.start_ns, skill=skill, repetition=log.repetition, event="started"),
        )
        for state in log.states:
            add(keys.ROBOT_STATE.key(cell), state)
        for k, observation in enumerate(log.observations):
            boxes = (
                [
                    OccluderBox(
                        x_min_px=300.0,
                        y_min_px=200.0,
                        x_max_px=360.0,
                        y_max_px=260.0,
                        class_name="apple",
                        score=0.9,
                        depth_m=0.35,
                    )
                ]
                if k % 10 == 0
                else []
            )
            add(
                keys.FINGERTIP.key(cell, camera=camera),
                observation.model_copy(
                    update={
                        "point_camera_m": (0.01, -0.02, 0.4),
                        "depth_m": 0.4,
                        "pixel_uv_px": (335.0, 210.0),
                        "occluder_boxes": boxes,
                    }
                ),
            )
        for truth in log.truth:
            add(keys.GROUND_TRUTH.key(cell, camera=camera), truth)
        for estimate in log.estimates:
            add(keys.ESTIMATE.key(cell), estimate)
        if preview:
            import cv2

            jpeg = cv2.imencode(".jpg", np.full((120, 160, 3), 90, np.uint8))[1].tobytes()
            for stamp in range(log.start_ns, log.stop_ns, 500_000_000):
                add(keys.PREVIEW.key(cell, camera=camera), CompressedImage.from_bytes(stamp, jpeg, camera=camera))
        add(
            keys.REPETITION_EVENT.key(cell),
            RepetitionEvent(stamp_ns=log.stop_ns + 1, skill=skill, repetition=log.repetition, event="stopped"),
        )
        if log.record is not None:
            add(
                keys.REPETITION_EVENT.key(cell),
                RepetitionEvent(stamp_ns=log.stop_ns + 2, skill=skill, repetition=log.repetition, event="trained"),
            )
            add(
                keys.MODEL.key(cell, skill=skill, repetition=log.repetition),
                log.record.model_copy(update={"stamp_ns": log.stop_ns + 3}),
                "reply",
            )
    return [(key, message, kind) for _, _, key, message, kind in sorted(stream, key=lambda item: item[:2])]
