"""One repetition's fusion on a fixed tick grid, independent of Zenoh (the service feeds it).

Tick ``k`` is at ``start + k * tick``. At each tick and for each camera, the
newest observation captured at or before the tick and not older than the
maximum age is fused with the model prediction, in the world frame, using the
camera pose at the observation's capture time. Everything depends only on the
stamps of the inputs, never on when they arrived, so a recording replayed into
a fresh instance gives the same estimate bit for bit -- with one exception,
which is recorded: an observation that arrives after a tick at or past its
capture stamp was fused (a *late arrival*) counts only from the next unfused
tick on. :attr:`RepetitionFusion.late_arrivals` lists each one with that tick,
and ``add(observation, first_tick=...)`` replays the same decision offline.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from laif.common.covariance import measurement_information
from laif.common.dmp import DMP, DMPConfig
from laif.common.fusion import fuse_batch
from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics, FingertipObservation, ModelRecord, RepetitionStats
from laif.common.model import Prior
from laif.services.fusion.settings import FusionSettings

# (camera name, capture stamp) -> world-from-camera (position (3,), rotation (3, 3)), or None if unknown.
PoseLookup = Callable[[str, int], tuple[FloatArray, FloatArray] | None]


@dataclass
class _Observation:
    stamp_ns: int
    pixel: FloatArray
    depth_m: float
    occluded: bool
    intrinsics: CameraIntrinsics
    measurement: tuple[FloatArray, FloatArray] | None = None  # world (point, information), once converted
    first_tick: int = 0  # the first tick that may use it (later than its stamp for a late arrival)


class RepetitionFusion:
    """Accumulates the fused estimate of one repetition tick by tick.

    Parameters
    ----------
    start_ns : repetition start (tick 0).
    prior : the model of this repetition.
    settings : the service's settings; the fusion uses the tick (``model.tick_s``), the oldest
        observation fused at a tick (``max_observation_age_s``) and the noise model (``camera_model``).
    poses : camera pose lookup at a capture time.
    fallback_point : (3,) prediction of the first repetition before anything was seen.
    """

    def __init__(self, start_ns: int, prior: Prior, settings: FusionSettings, poses: PoseLookup,
                 fallback_point: FloatArray) -> None:
        self.start_ns = start_ns
        self.prior = prior
        self.settings = settings
        self._poses = poses
        self._tick_ns = int(round(settings.model.tick_s * 1e9))
        self._max_age_ns = int(round(settings.max_observation_age_s * 1e9))
        self._observations: dict[str, list[_Observation]] = {}
        self._held_point = np.asarray(fallback_point, dtype=float)
        self._estimates: list[FloatArray] = []
        self._covariances: list[FloatArray] = []
        self._predictions: list[FloatArray] = []
        self._model_covariances: list[FloatArray] = []
        self._measured: list[np.ndarray] = []
        self.ticks_without_pose = 0
        self.late_observations = 0
        # (camera, seq, stamp_ns, first tick that may use it) of every observation that arrived after a
        # tick at or past its stamp was fused: what an offline re-run needs to decide the same way.
        self.late_arrivals: list[tuple[str, int, int, int]] = []

    @property
    def ticks(self) -> int:
        return sum(len(chunk) for chunk in self._measured)

    def tick_stamp_ns(self, k: int) -> int:
        return self.start_ns + k * self._tick_ns

    def tick_stamps_ns(self, first: int, end: int) -> np.ndarray:
        """Stamps (end - first,) of ticks ``first`` to ``end - 1``, int64 ns."""
        return self.start_ns + np.arange(first, end, dtype=np.int64) * self._tick_ns

    def add(self, observation: FingertipObservation, first_tick: int | None = None) -> bool:
        """Queue an observation (hand seen, pixel known); returns whether it was queued.

        An observation arriving after a tick at or past its capture stamp was
        fused is a late arrival: it is used from the next unfused tick on (and
        listed in :attr:`late_arrivals`); one too old for any unfused tick is
        dropped and counted in :attr:`late_observations`.

        ``first_tick`` replays a recorded decision instead: the observation is
        used from that tick on only, whatever has been fused. Adding every
        observation of a recorded repetition (with the recorded late arrivals'
        first ticks) and then advancing in one call reproduces the live run.
        """
        if not observation.hand_detected or observation.pixel_uv_px is None:
            return False
        ticks = self.ticks
        if first_tick is None:
            first_tick = 0
            if ticks > 0 and observation.stamp_ns <= self.tick_stamp_ns(ticks - 1):
                first_tick = ticks
                if len(self.late_arrivals) < 100_000:
                    self.late_arrivals.append((observation.camera, observation.seq, observation.stamp_ns, ticks))
        if observation.stamp_ns < self.tick_stamp_ns(max(ticks - 1, 0)) - self._max_age_ns:
            self.late_observations += 1
            return False
        queue = self._observations.setdefault(observation.camera, [])
        entry = _Observation(
            observation.stamp_ns, np.array(observation.pixel_uv_px),
            observation.depth_m if observation.depth_m is not None else math.nan, observation.occluded,
            observation.intrinsics,
            first_tick=first_tick,
        )
        stamps = [o.stamp_ns for o in queue]
        queue.insert(bisect.bisect_right(stamps, entry.stamp_ns), entry)
        return True

    def advance(self, until_ns: int) -> tuple[int, int]:
        """Fuse every tick at or before ``until_ns``; returns the range ``[first, end)`` of new ticks."""
        first = self.ticks
        end = max(first, (until_ns - self.start_ns) // self._tick_ns + 1)
        if end == first:
            return first, first
        k = np.arange(first, end)
        cameras = sorted(self._observations)
        n, m = end - first, max(1, len(cameras))
        points, information, valid = np.zeros((n, m, 3)), np.zeros((n, m, 3, 3)), np.zeros((n, m), dtype=bool)
        x1 = np.empty((n, 3))
        for row, tick in enumerate(k):
            stamp = self.tick_stamp_ns(int(tick))
            x1[row] = self._prediction(int(tick))
            for column, camera in enumerate(cameras):
                observation = self._newest(camera, stamp, int(tick))
                if observation is None:
                    continue
                converted = self._convert(camera, observation, x1[row])
                if converted is None:
                    continue
                points[row, column], information[row, column] = converted
                valid[row, column] = True
                if self.prior.x1 is None:
                    self._held_point = converted[0]
        Q = self.prior.covariance(k)
        estimate, P = fuse_batch(x1, Q, points, information, valid)
        self._estimates.append(estimate)
        self._covariances.append(P)
        self._predictions.append(x1)
        self._model_covariances.append(np.array(Q))
        self._measured.append(valid.sum(axis=1))
        self._forget_before(self.tick_stamp_ns(end - 1) - self._max_age_ns)
        return first, end

    def latest(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int] | None:
        """The newest tick's (estimate, P, x1, Q, measurements), or None before the first tick."""
        if not self._estimates:
            return None
        return (self._estimates[-1][-1], self._covariances[-1][-1], self._predictions[-1][-1],
                self._model_covariances[-1][-1], int(self._measured[-1][-1]))

    def result(self) -> tuple[FloatArray, FloatArray, FloatArray, np.ndarray]:
        """Tick times (N,), estimate (N, 3), P (N, 3, 3), measurements per tick (N,)."""
        n = self.ticks
        return (np.arange(n) * self.settings.model.tick_s, np.concatenate(self._estimates),
                np.concatenate(self._covariances), np.concatenate(self._measured))

    def _prediction(self, tick: int) -> FloatArray:
        prediction = self.prior.prediction(tick)
        return self._held_point if prediction is None else prediction

    def _newest(self, camera: str, stamp_ns: int, tick: int) -> _Observation | None:
        queue = self._observations[camera]
        index = bisect.bisect_right([o.stamp_ns for o in queue], stamp_ns) - 1
        while index >= 0 and queue[index].first_tick > tick:  # only with replayed late arrivals
            index -= 1
        if index < 0 or stamp_ns - queue[index].stamp_ns > self._max_age_ns:
            return None
        return queue[index]

    def _convert(self, camera: str, observation: _Observation, x1: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        if observation.measurement is None:
            pose = self._poses(camera, observation.stamp_ns)
            if pose is None:
                self.ticks_without_pose += 1
                return None
            position, rotation = pose
            model = self.settings.camera_model
            nominal = float((rotation.T @ (x1 - position))[2])
            measurement = measurement_information(
                observation.pixel, np.array(observation.depth_m), observation.intrinsics, model,
                observation.occluded, camera_rotation=rotation, camera_position=position,
                nominal_depth=np.array(max(nominal, model.depth_min_m)),
            )
            observation.measurement = (measurement.point, measurement.information)
        return observation.measurement

    def _forget_before(self, stamp_ns: int) -> None:
        for camera, queue in self._observations.items():
            # Keep the newest observation at or before the cut: later ticks may still use it.
            index = bisect.bisect_right([o.stamp_ns for o in queue], stamp_ns) - 1
            if index > 0:
                del queue[:index]


def min_training_ticks(dmp_config: DMPConfig) -> int:
    """The fewest ticks a repetition needs for :func:`train` to fit its DMP.

    :meth:`DMP.fit` needs three samples for second derivatives and, with the
    default forcing objective and Savitzky-Golay derivatives, at least
    ``savgol_window`` samples (21 by default: 40 ms at 2 ms ticks).

    Parameters
    ----------
    dmp_config : the DMP options training uses.

    Returns
    -------
    int
        The minimum number of ticks.
    """
    needed = 3
    if dmp_config.objective == "forcing" and dmp_config.derivative == "savgol":
        needed = max(needed, dmp_config.savgol_window)
    return needed


def train(skill: str, repetition: int, stamp_ns: int, t: FloatArray, estimate: FloatArray, P: FloatArray,
          measured: np.ndarray, dmp_config: DMPConfig) -> ModelRecord:
    """Train the DMP on a repetition's fused estimate and keep only what the next repetition needs.

    Returns the record of W (the DMP), P(t), the fit residual and the statistics.

    Raises
    ------
    ValueError
        With fewer than :func:`min_training_ticks` ticks (naming both numbers).
    """
    minimum = min_training_ticks(dmp_config)
    if t.shape[0] < minimum:
        raise ValueError(f"a repetition of {t.shape[0]} ticks is too short to train a DMP: "
                         f"at least {minimum} are needed")
    dmp = DMP.fit(t, estimate, dmp_config)
    residual = dmp.residual(t, estimate)
    det = np.linalg.det(P)
    stats = RepetitionStats(ticks=int(t.shape[0]), measured_ticks=int(np.count_nonzero(measured)),
                            duration_s=float(t[-1]), mean_det_P=float(det.mean()), max_det_P=float(det.max()))
    tick = float(t[1] - t[0])
    return ModelRecord(
        stamp_ns=stamp_ns, frame_id="base", skill=skill, repetition=repetition, dmp=dmp.to_record(),
        covariance_dt_s=tick, covariances_m2=[tuple(map(tuple, p)) for p in P.tolist()],
        fit_residual_m=[tuple(r) for r in residual.tolist()], stats=stats,
    )

