"""Fusing recorded observations without Zenoh: the researcher's way into the repetition pipeline.

A repetition is one camera's fingertip pixels and depths, the camera's pose at
each, and their times; :func:`fuse_repetition` runs them through the pipeline
the fusion service runs (:class:`~laif.common.repetition.RepetitionFusion`:
the same alignment, end, spread and training) and returns the model record the
service would store. Repetition after repetition, the previous records are the
model and the spread's evidence::

    records = []
    for observed in read_observations_csv(path, intrinsics):
        records.append(fuse_repetition(observed, records))

The CSV has one row per observation: ``repetition, t_s, u_px, v_px, depth_m,
x_m, y_m, z_m, qw, qx, qy, qz`` (the camera's world position and orientation at
the observation, a unit quaternion; an empty or NaN depth is a missing one;
``t_s`` since the repetition's start), and optionally ``occluded`` (0 or 1).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from laif.common.errors import SettingsError
from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics, CameraNoise, ModelRecord
from laif.common.model import prior_for
from laif.common.observation import seen_fingertip
from laif.common.pose_history import PoseHistory
from laif.common.repetition.fusion import RepetitionFusion, camera_pose_lookup
from laif.common.repetition.settings import CameraMount, RepetitionSettings

#: The first tick's stamp of an offline repetition (any positive time).
START_NS = 1_000_000_000
CSV_COLUMNS = ("repetition", "t_s", "u_px", "v_px", "depth_m", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")


@dataclass(frozen=True)
class ObservedRepetition:
    """One repetition as one camera saw it (K observations, in time order).

    Attributes
    ----------
    t_s : (K,) observation times since the repetition's start.
    pixel_uv_px : (K, 2) the undistorted fingertip pixels.
    depth_m : (K,) the depths along the optical axis (NaN: missing).
    camera_position_m : (K, 3) the camera's world position at each; ``camera_quat_wxyz`` (K, 4) its
        orientation (world from camera, OpenCV optical frame).
    intrinsics : the camera's.
    noise : the camera's identified noise (None: the settings' assumed one).
    occluded : (K,) whether an occluder hid the fingertip (None: never).
    """

    t_s: FloatArray
    pixel_uv_px: FloatArray
    depth_m: FloatArray
    camera_position_m: FloatArray
    camera_quat_wxyz: FloatArray
    intrinsics: CameraIntrinsics
    noise: CameraNoise | None = None
    occluded: np.ndarray | None = None


def fuse_repetition(
    observed: ObservedRepetition,
    previous: Sequence[ModelRecord] = (),
    settings: RepetitionSettings | None = None,
    skill: str = "offline",
    duration_s: float | None = None,
) -> ModelRecord:
    """The model record of one repetition, fused and trained as the fusion service does.

    Parameters
    ----------
    observed : the repetition's observations.
    previous : the skill's earlier records, oldest first (the newest is the model; all are the spread's
        evidence); empty for the first repetition.
    settings : the pipeline's settings (default: the fusion service's defaults, for camera ``camera``).
    skill : the record's skill name.
    duration_s : where the operator stopped it (default: its last observation); the data may end it sooner.
    """
    settings = settings or RepetitionSettings(cameras=[CameraMount(name="camera")])
    camera = settings.cameras[0].name
    t = np.asarray(observed.t_s, dtype=float)
    if t.ndim != 1 or t.size == 0 or np.any(np.diff(t) <= 0):
        raise ValueError("t_s must hold increasing observation times")
    stamps = START_NS + np.rint(t * 1e9).astype(np.int64)
    robot = PoseHistory(capacity=t.size + 1)
    for stamp, position, quat in zip(
        stamps.tolist(), observed.camera_position_m, observed.camera_quat_wxyz, strict=True
    ):
        robot.add(stamp, np.asarray(position, dtype=float), np.asarray(quat, dtype=float))
    latest = max(previous, key=lambda r: r.repetition) if previous else None
    fusion = RepetitionFusion(
        START_NS, prior_for(latest, settings.model), settings, camera_pose_lookup(settings.cameras, robot)
    )
    occluded = np.zeros(t.size, dtype=bool) if observed.occluded is None else np.asarray(observed.occluded, bool)
    for seq, (stamp, pixel, depth) in enumerate(
        zip(stamps.tolist(), observed.pixel_uv_px, observed.depth_m, strict=True)
    ):
        fusion.add(
            seen_fingertip(
                (float(pixel[0]), float(pixel[1])),
                float(depth),
                observed.intrinsics,
                stamp_ns=stamp,
                frame_id=f"{camera}_optical",
                camera=camera,
                seq=seq,
                occluded=bool(occluded[seq]),
                noise=observed.noise,
            )
        )
    stop = START_NS + int(round((t[-1] if duration_s is None else duration_s) * 1e9))
    fusion.advance(stop)
    end = fusion.tick_stamp_ns(fusion.ticks - 1)
    return fusion.training_record(skill, 1 if latest is None else latest.repetition + 1, end, settings.dmp, previous)


def read_observations_csv(
    path: Path | str, intrinsics: CameraIntrinsics, noise: CameraNoise | None = None
) -> list[ObservedRepetition]:
    """The repetitions of an observations CSV (module docstring), in the order of their numbers.

    Raises
    ------
    SettingsError
        Naming the file, the line and what is wrong with it.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as stream:
            reader = csv.DictReader(stream)
            missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
            if missing:
                raise SettingsError(
                    f"{path}: the header lacks {', '.join(missing)} (columns: {', '.join(CSV_COLUMNS)}[, occluded])"
                )
            rows: dict[int, list[list[float]]] = {}
            for line, row in enumerate(reader, start=2):
                try:
                    values = [float(row[c]) if c != "depth_m" or row[c].strip() else math.nan for c in CSV_COLUMNS]
                    values.append(float(row.get("occluded") or 0.0))
                except ValueError as exc:
                    raise SettingsError(f"{path}, line {line}: {exc}") from None
                rows.setdefault(int(values[0]), []).append(values[1:])
    except OSError as exc:
        raise SettingsError(f"{path}: {exc.strerror or exc}") from None
    repetitions = []
    for number in sorted(rows):
        table = np.array(rows[number], dtype=float)
        repetitions.append(
            ObservedRepetition(
                table[:, 0],
                table[:, 1:3],
                table[:, 3],
                table[:, 4:7],
                table[:, 7:11],
                intrinsics,
                noise,
                table[:, 11] > 0.5,
            )
        )
    if not repetitions:
        raise SettingsError(f"{path}: no observations")
    return repetitions
