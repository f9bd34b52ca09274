"""One repetition's fusion on a fixed tick grid, independent of Zenoh: the code that the fusion service, ``laif
fuse`` and the offline study all drive.

The caller passes in what differs between them: the camera pose lookup (the
robot states over Zenoh, a recording's, the simulated robot's), the clock
(``advance(until_ns)``: the wall clock a little behind real time, a recorded
stop, the simulated time) and the end (the data's own, :mod:`.end`, or only the
caller's stop).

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from laif.common.alignment import (
    aligned_model,
    interpolate_ticks,
    model_at_phase,
    motion_over_age,
    repetition_duration_s,
    resting_point,
    to_reference,
)
from laif.common.covariance import depth_is_valid, measurement_information
from laif.common.dmp import DMPConfig
from laif.common.fusion import fuse_batch
from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics, CameraNoise, FingertipObservation, FusionEstimate, ModelRecord
from laif.common.model import Prior, resampled
from laif.common.phase import PhaseFilter, PhaseModel
from laif.common.pose_history import PoseHistory
from laif.common.repetition.end import EndDetector, EndReason
from laif.common.repetition.rest import trailing_rest
from laif.common.repetition.settings import CameraMount, RepetitionSettings
from laif.common.repetition.training import on_phase_grid, phase_grid, spread_and_mean, tick_information, train
from laif.common.spread import PhaseObservations, smooth_along_phase

# (camera name, capture stamp) -> world-from-camera (position (3,), rotation (3, 3)), or None if unknown.
PoseLookup = Callable[[str, int], tuple[FloatArray, FloatArray] | None]


def camera_pose_lookup(cameras: Sequence[CameraMount], robot_poses: PoseHistory) -> PoseLookup:
    """The pose of each of ``cameras`` at a capture stamp: a fixed camera's own, a robot camera's interpolated
    in the robot's camera poses ``robot_poses`` (None where they do not reach)."""
    mounts = {camera.name: camera for camera in cameras}

    def pose_at(camera: str, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        mount = mounts[camera]
        return mount.fixed_pose() if mount.mount == "fixed" else robot_poses.at(stamp_ns)

    return pose_at


@dataclass(frozen=True)
class RepetitionTrace:
    """What a repetition's ticks were fused from and to, live (N ticks).

    Attributes
    ----------
    t_s : (N,) tick times since the start.
    estimate_m : (N, 3) the fused estimate; ``P_m2`` (N, 3, 3) its covariance.
    prediction_m : (N, 3) the model's prediction x1 at the tick (at its estimated phase when aligned);
        ``Q_m2`` (N, 3, 3) its covariance.
    measurements : (N,) how many measurements each tick fused.
    phase : (N, 3) the live phase, its std and its rate (NaN on the clock).
    """

    t_s: FloatArray
    estimate_m: FloatArray
    P_m2: FloatArray
    prediction_m: FloatArray
    Q_m2: FloatArray
    measurements: np.ndarray
    phase: FloatArray


@dataclass
class _Observation:
    camera: str
    stamp_ns: int
    pixel: FloatArray
    depth_m: float
    occluded: bool
    intrinsics: CameraIntrinsics
    measurement: tuple[FloatArray, FloatArray] | None = None  # world (point, information), once converted
    noise: CameraNoise | None = None  # its camera's identified noise
    first_tick: int = 0  # the first tick that may use it (later than its stamp for a late arrival)
    # On the clock, the model's prediction at its capture tick: a later tick fuses it moved by the model's
    # motion since (compensate_motion; aligned, the motion is taken at the tick's phase and rate).
    capture_prediction: FloatArray | None = None


class RepetitionFusion:
    """Accumulates the fused estimate of one repetition tick by tick.

    Parameters
    ----------
    start_ns : repetition start (tick 0).
    prior : the model of this repetition.
    settings : the tick (``model.tick_s``), the oldest observation fused at a tick (``max_observation_age_s``),
        the noise model (``camera_model``), the alignment (``align``, ``phase``) and the data's end (``end``).
    poses : camera pose lookup at a capture time (:func:`camera_pose_lookup`).
    phase_model : aligned, the phase model of ``prior`` built beforehand (:func:`phase_model_of`), so that the
        start does not wait for it; None: built here.
    """

    def __init__(
        self,
        start_ns: int,
        prior: Prior,
        settings: RepetitionSettings,
        poses: PoseLookup,
        phase_model: PhaseModel | None = None,
    ) -> None:
        self.start_ns = start_ns
        self.prior = prior
        self.settings = settings
        self._poses = poses
        self._tick_ns = int(round(settings.model.tick_s * 1e9))
        self._max_age_ns = int(round(settings.max_observation_age_s * 1e9))
        self._observations: dict[str, list[_Observation]] = {}
        self._held_point = np.array(settings.scene_centre_m)  # the first repetition's, until the hand is seen
        self._estimates: list[FloatArray] = []
        self._covariances: list[FloatArray] = []
        self._predictions: list[FloatArray] = []
        self._model_covariances: list[FloatArray] = []
        self._measured: list[np.ndarray] = []
        self._ticks = 0
        # Each tick's measurements, kept for the re-fusion on the smoothed phase map at the end.
        self._tick_measurements: list[tuple[FloatArray, FloatArray, np.ndarray]] = []
        self.phase_model = phase_model or phase_model_of(prior, settings)
        if self.phase_model is not None:
            self._phase = PhaseFilter(self.phase_model)
        self._end = EndDetector(settings.end, prior.duration_s, aligned=self.phase_model is not None)
        self._smoothed: FloatArray | None = None
        self._waiting: list[_Observation] = []  # queued, not yet due at a tick (for the phase filter and the end)
        self._seen: list[_Observation] = []  # every observation converted to the world frame, in that order
        self._phases: list[FloatArray] = []  # (n, 3) per chunk of ticks: phase, its std, rate
        # Why and at which tick the data ended the repetition (see laif.common.repetition.end); no tick after it
        # is fused.
        self.end_reason: EndReason | None = None
        self.end_tick: int | None = None
        self.ticks_without_pose = 0
        self.late_observations = 0
        # (camera, seq, stamp_ns, first tick that may use it) of every observation that arrived after a
        # tick at or past its stamp was fused: what an offline re-run needs to decide the same way.
        self.late_arrivals: list[tuple[str, int, int, int]] = []
        # Per camera, the capture stamp of the newest observation received: the replays take exactly the
        # observations stamped at or before it, whatever the recorder's arrival order around the end.
        self.received_through_ns: dict[str, int] = {}

    @property
    def motion_end_s(self) -> float | None:
        """When, by the data, the person's motion ended (seconds since the start): the phase at the model's end or
        the start of the rest that ended the repetition (the end fires once it has held); None otherwise."""
        return self._end.motion_end_s if self.end_reason in ("phase_end", "rest") else None

    @property
    def max_duration_s(self) -> float:
        """The longest this repetition may last (``[end]``'s limit for its model, or without one)."""
        return self._end.max_duration_s

    @property
    def ticks(self) -> int:
        """How many ticks have been fused."""
        return self._ticks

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
        newest = self.received_through_ns.get(observation.camera, observation.stamp_ns)
        self.received_through_ns[observation.camera] = max(newest, observation.stamp_ns)
        if not observation.hand_detected or observation.pixel_uv_px is None:
            return False
        ticks = self.ticks
        if first_tick is None:
            first_tick = 0
            if ticks > 0 and observation.stamp_ns <= self.tick_stamp_ns(ticks - 1):
                first_tick = ticks
        if first_tick > 0 and len(self.late_arrivals) < 100_000:  # decided here, or a replayed decision
            self.late_arrivals.append((observation.camera, observation.seq, observation.stamp_ns, first_tick))
        # Too old for any tick it may be used at (a replayed late arrival: dropped as it was live).
        if observation.stamp_ns < self.tick_stamp_ns(max(ticks, first_tick, 1) - 1) - self._max_age_ns:
            self.late_observations += 1
            return False
        queue = self._observations.setdefault(observation.camera, [])
        entry = _Observation(
            observation.camera,
            observation.stamp_ns,
            np.array(observation.pixel_uv_px),
            observation.depth_m if observation.depth_m is not None else math.nan,
            observation.occluded,
            observation.intrinsics,
            noise=observation.noise,
            first_tick=first_tick,
        )
        stamps = [o.stamp_ns for o in queue]
        queue.insert(bisect.bisect_right(stamps, entry.stamp_ns), entry)
        self._waiting.append(entry)
        return True

    def advance(self, until_ns: int) -> tuple[int, int]:
        """Fuse every tick at or before ``until_ns``; returns the range ``[first, end)`` of new ticks.

        Each tick first takes the observations it may use (in stamp order): the end rules see them and, aligned,
        the phase filter weighs them, and the tick takes the model at the estimated phase. The tick at which the
        data ends the repetition (:attr:`end_tick`) is the last one ever fused.
        """
        first = self.ticks
        end = max(first, (until_ns - self.start_ns) // self._tick_ns + 1)
        if self.end_tick is not None:
            end = min(end, self.end_tick + 1)
        if end <= first:
            return first, first
        ticks = np.arange(first, end)
        phases = np.full((ticks.size, 3), np.nan)
        tick_s = self.settings.model.tick_s
        for row, tick in enumerate(ticks.tolist()):
            due = self._due(self.tick_stamp_ns(tick), tick)
            for observation in due:
                self._end.seen(self._time_s(observation))
            if self.phase_model is not None:
                phases[row] = self._phase_step(due, tick)
            else:
                self._clock_step(due)
            reason = self._end.ended(tick * tick_s)
            if reason is not None:
                self.end_reason, self.end_tick = reason, tick
                ticks, phases, end = ticks[: row + 1], phases[: row + 1], tick + 1
                break
        if self.phase_model is None:
            x1, Q = np.empty((ticks.size, 3)), self.prior.covariance(ticks)  # x1 below: it may hold the last point
        else:
            x1, Q = model_at_phase(
                self.prior.x1,  # type: ignore[arg-type]
                self.prior.Q,
                phases[:, 0],
                phases[:, 1],
                tick_s,
            )
        cameras = sorted(self._observations)
        n, m = ticks.size, max(1, len(cameras))
        points, information, valid = np.zeros((n, m, 3)), np.zeros((n, m, 3, 3)), np.zeros((n, m), dtype=bool)
        captured = np.full((n, m), -1, dtype=np.int64)
        shift = np.zeros((n, m, 3))
        for row, tick in enumerate(ticks):
            stamp = self.tick_stamp_ns(int(tick))
            if self.phase_model is None:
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
                captured[row, column] = observation.stamp_ns
                if self.settings.compensate_motion and observation.capture_prediction is not None:
                    shift[row, column] = x1[row] - observation.capture_prediction
                if self.prior.x1 is None:
                    self._held_point = converted[0]
        if self.settings.compensate_motion and self.phase_model is not None:
            shift = self._motion_at_rate(phases, captured, valid, ticks)
        estimate, P = fuse_batch(x1, Q, points + shift, self._aged(information, captured, valid, ticks), valid)
        self._estimates.append(estimate)
        self._covariances.append(P)
        self._predictions.append(x1)
        self._model_covariances.append(Q)
        self._measured.append(valid.sum(axis=1))
        self._ticks = end
        self._tick_measurements.append((points, information, valid, captured))
        self._phases.append(phases)
        self._forget_before(self.tick_stamp_ns(end - 1) - self._max_age_ns)
        return first, end

    def _due(self, stamp_ns: int, tick: int) -> list[_Observation]:
        """The waiting observations that tick ``tick`` (at ``stamp_ns``) may use, in stamp order."""
        if not self._waiting:
            return []
        due = [o for o in self._waiting if o.stamp_ns <= stamp_ns and o.first_tick <= tick]
        if due:
            self._waiting = [o for o in self._waiting if not (o.stamp_ns <= stamp_ns and o.first_tick <= tick)]
        return sorted(due, key=lambda o: (o.stamp_ns, o.camera))

    def _time_s(self, observation: _Observation) -> float:
        """An observation's capture time, seconds since the start (0 for one captured before it)."""
        return max(observation.stamp_ns - self.start_ns, 0) / 1e9

    def _phase_step(self, due: list[_Observation], tick: int) -> FloatArray:
        """Weigh the observations ``due`` at ``tick`` (stamp order); (phase, std, rate) of the tick."""
        for observation in due:
            t_s = self._time_s(observation)
            at = model_at_phase(
                self.prior.x1,  # type: ignore[arg-type]
                self.prior.Q,
                np.array([self._phase.phase_at(t_s)]),
                np.zeros(1),
                self.settings.model.tick_s,
            )[0][0]
            if self._convert(observation.camera, observation, at) is None:
                continue
            assert observation.measurement is not None
            self._end.phased(self._phase.observe(t_s, *observation.measurement))
            if depth_is_valid(np.array(observation.depth_m), self.settings.camera_model):
                self._end.located(t_s, *observation.measurement)
        t_s = tick * self.settings.model.tick_s
        estimate = self._phase.estimate()
        return np.array([self._phase.phase_at(t_s), estimate.phase_std_s, estimate.rate])

    def _clock_step(self, due: list[_Observation]) -> None:
        """On the clock: the model's prediction at each due observation's capture tick; without a model, the
        first repetition's rest sees its observations with a depth (their point does not depend on a
        prediction)."""
        for observation in due:
            if self.prior.x1 is not None:
                observation.capture_prediction = self.prior.prediction(
                    int((observation.stamp_ns - self.start_ns) // self._tick_ns)
                )
            elif depth_is_valid(np.array(observation.depth_m), self.settings.camera_model):
                converted = self._convert(observation.camera, observation, self._held_point)
                if converted is not None:
                    self._end.located(self._time_s(observation), *converted)

    def estimate(self, skill: str, repetition: int) -> FusionEstimate | None:
        """The newest tick's estimate as fusion publishes it, or None before the first tick."""
        if not self._estimates:
            return None
        tick = self.ticks - 1
        phase, phase_std, rate = (float(value) for value in self._phases[-1][-1])
        aligned = not math.isnan(phase)
        return FusionEstimate(
            stamp_ns=self.tick_stamp_ns(tick),
            frame_id="base",
            skill=skill,
            repetition=repetition,
            tick=tick,
            t_s=tick * self.settings.model.tick_s,
            position_m=tuple(self._estimates[-1][-1]),
            covariance_m2=_rows(self._covariances[-1][-1]),
            prediction_m=tuple(self._predictions[-1][-1]),
            model_covariance_m2=_rows(self._model_covariances[-1][-1]),
            measurements=int(self._measured[-1][-1]),
            phase_s=phase if aligned else None,
            phase_std_s=phase_std if aligned else None,
            phase_rate=rate if aligned else None,
        )

    def trace(self) -> RepetitionTrace:
        """Every fused tick so far (:class:`RepetitionTrace`)."""
        t, estimate, P, measured = self.result()
        return RepetitionTrace(
            t,
            estimate,
            P,
            np.concatenate(self._predictions),
            np.concatenate(self._model_covariances),
            measured,
            np.concatenate(self._phases),
        )

    def result(self) -> tuple[FloatArray, FloatArray, FloatArray, np.ndarray]:
        """Tick times (N,), estimate (N, 3), P (N, 3, 3), measurements per tick (N,)."""
        n = self.ticks
        return (
            np.arange(n) * self.settings.model.tick_s,
            np.concatenate(self._estimates),
            np.concatenate(self._covariances),
            np.concatenate(self._measured),
        )

    def training_record(
        self, skill: str, repetition: int, stamp_ns: int, dmp_config: DMPConfig, history: Sequence[ModelRecord] = ()
    ) -> ModelRecord:
        """The trained model of the repetition so far (:func:`~laif.common.repetition.training.train`).

        Aligned, the repetition is first fused again on its phase map smoothed over all of its observations,
        resampled on the model's reference ticks and trained there with its own duration as the time scale;
        the record keeps the phase map. The first repetition (no model) is cut where the hand came to rest: its
        time is the reference time from then on, and a rest at its end would hold every later repetition's
        phase back. Where the hand rested at the end, the goal is the rest fused from all of its observations.
        With the person's spread estimated, the DMP learns the skill's mean over this repetition and those of
        ``history`` (the skill's previous records).
        """
        trace = self.trace()
        tick_s = self.settings.model.tick_s
        points, information, valid, captured = (
            np.concatenate(parts) for parts in zip(*self._tick_measurements, strict=True)
        )
        seen = sorted(self._seen, key=lambda o: o.stamp_ns)
        observed = np.array([o.measurement[0] for o in seen]).reshape(-1, 3)  # type: ignore[index]
        weights = np.array([o.measurement[1] for o in seen]).reshape(-1, 3, 3)  # type: ignore[index]
        rest = np.zeros(len(seen), dtype=bool)
        ticks = trace.t_s.shape[0]  # the ticks kept for training
        phase_map: FloatArray | None = None
        x1, Q = trace.prediction_m, trace.Q_m2
        estimate, P = trace.estimate_m, trace.P_m2
        if self.phase_model is not None and self.prior.x1 is not None:
            times = np.array([self._time_s(o) for o in seen])
            aligned = aligned_model(
                self.phase_model, self.prior.x1, self.prior.Q, times, observed, weights, ticks, tick_s
            )
            x1, Q, phase_map = aligned.x1_m, aligned.Q_m2, aligned.phase_s
            if self.settings.compensate_motion:
                points = points + self._motion_since_capture(x1, captured, valid)
            estimate, P = fuse_batch(
                x1, Q, points, self._aged(information, captured, valid, np.arange(information.shape[0])), valid
            )
            if self.motion_end_s is not None:
                rest = times >= self.motion_end_s
        elif self.prior.x1 is None:
            first = trailing_rest(
                observed, weights, self.settings.end.rest_radius_m, np.array([self._time_s(o) for o in seen])
            )
            # A rest as long as one that ends a repetition (a shorter one may be a slow arrival, within the noise).
            if (
                0 < first < len(seen) - 1
                and (seen[-1].stamp_ns - seen[first].stamp_ns) / 1e9 >= self.settings.end.trim_rest_s
            ):
                rest[first:] = True
                ticks = min(ticks, self._tick_of(seen[first]) + 1)
        elif self.settings.compensate_motion:  # on the clock: as the live fusion moved them
            points = points + self._motion_since_capture(x1, captured, valid)
        goal = None
        if rest.any():
            goal = resting_point(x1[ticks - 1], Q[ticks - 1], observed[rest], weights[rest])[0]
        kept = slice(0, ticks)
        if phase_map is None:
            reference_ticks, own_phase = ticks, trace.t_s[:ticks]
            model_t, estimate_ref, P_ref = own_phase, estimate[kept].copy(), P[kept]
        else:
            assert self.phase_model is not None and self.prior.x1 is not None
            reference_ticks, own_phase = self.prior.x1.shape[0], phase_map
            duration = repetition_duration_s(phase_map, self.phase_model.duration_s, tick_s)
            model_t = np.arange(reference_ticks) * tick_s * (duration / self.phase_model.duration_s)
            estimate_ref = to_reference(phase_map, estimate, reference_ticks, tick_s)
            P_ref = to_reference(phase_map, P, reference_ticks, tick_s)
        if goal is not None:
            estimate_ref[-1] = goal
        target, spread = estimate_ref, None
        model = self.settings.model
        if model.estimates_spread:
            grid = phase_grid(reference_ticks, tick_s, model.spread_grid_s)
            tick_lam, tick_eta = tick_information(points[kept], information[kept], valid[kept])
            lam, eta = on_phase_grid(own_phase, tick_lam, grid), on_phase_grid(own_phase, tick_eta, grid)
            if goal is not None:  # the goal: every observation of the rest, once each
                lam[-1] = weights[rest].sum(axis=0)
                eta[-1] = np.einsum("kij,kj->i", weights[rest], observed[rest])
            grid_s = float(grid[1] - grid[0])
            spread, mean = spread_and_mean(
                history,
                lam,
                eta,
                self._own_observations(seen, phase_map, ticks),
                resampled(estimate_ref, tick_s, grid.size, grid_s),
                grid_s,
                model,
            )
            target = resampled(mean, grid_s, reference_ticks, tick_s)
        return train(
            skill,
            repetition,
            stamp_ns,
            model_t,
            target,
            P_ref,
            trace.measurements[kept],
            dmp_config,
            phase_map_s=phase_map,
            tick_s=tick_s,
            model=model,
            spread=spread,
        )

    def _aged(self, information: FloatArray, captured: np.ndarray, valid: np.ndarray, ticks: np.ndarray) -> FloatArray:
        """The measurements' information (n, K, 3, 3) at ticks ``ticks`` (n,), less by their age: the hand moved
        since their capture (stamps (n, K)) by ``motion_noise_m_s`` times the age more than the model says,
        ``L (I + a^2 L)^-1`` (the information of ``L^-1 + a^2 I``, for a rank-deficient ``L`` too)."""
        noise = self.settings.motion_noise_m_s
        if noise <= 0:
            return information
        age_s = np.where(valid, (self.tick_stamps_ns(int(ticks[0]), int(ticks[-1]) + 1)[:, None] - captured) / 1e9, 0.0)
        spread = (noise * np.maximum(age_s, 0.0))[..., None, None] ** 2
        return np.linalg.solve(np.eye(3) + spread * information, information)

    def _own_observations(
        self, seen: list[_Observation], phase_map: FloatArray | None, ticks: int
    ) -> PhaseObservations:
        """The repetition's observations with a depth, not occluded, within its trained ticks, each once at its
        phase (the phase map at its capture, or its own time)."""
        kept = [
            o
            for o in seen
            if not o.occluded
            and self._tick_of(o) < ticks
            and depth_is_valid(np.array(o.depth_m), self.settings.camera_model)
        ]
        capture = np.array([self._tick_of(o) for o in kept], dtype=float)
        tick_s = self.settings.model.tick_s
        phase = capture * tick_s if phase_map is None else interpolate_ticks(phase_map, capture)
        points = np.array([o.measurement[0] for o in kept]).reshape(-1, 3)  # type: ignore[index]
        information = np.array([o.measurement[1] for o in kept]).reshape(-1, 3, 3)  # type: ignore[index]
        return PhaseObservations(phase, points, np.linalg.inv(information) if kept else information)

    def _motion_at_rate(
        self, phases: FloatArray, captured: np.ndarray, valid: np.ndarray, ticks: np.ndarray
    ) -> FloatArray:
        """(n, K, 3) aligned, live: the model's motion over each measurement's age (n, K) at the tick's phase and
        rate (one estimate for both ends: a jump of the phase estimate between the capture and the tick is not
        motion)."""
        age_s = (self.tick_stamps_ns(int(ticks[0]), int(ticks[-1]) + 1)[:, None] - captured) / 1e9
        return motion_over_age(
            self._smooth_model(), phases[:, 0], phases[:, 2], age_s, valid, self.settings.model.tick_s
        )

    def _smooth_model(self) -> FloatArray:
        """The model's path smoothed over 0.1 s either side: its motion over an observation's age without the
        short wiggles a model learned from noisy repetitions carries."""
        if self._smoothed is None:
            assert self.prior.x1 is not None
            self._smoothed = smooth_along_phase(self.prior.x1, int(round(0.1 / self.settings.model.tick_s)))
        return self._smoothed

    def _motion_since_capture(self, x1: FloatArray, captured: np.ndarray, valid: np.ndarray) -> FloatArray:
        """(n, K, 3) the motion of the per-tick model ``x1`` (n, 3) from the capture of each tick's measurements
        (stamps (n, K)) to the tick, zero where ``valid`` (n, K) is not."""
        n, k = captured.shape
        at_capture = interpolate_ticks(x1, ((captured - self.start_ns) / self._tick_ns).ravel()).reshape(n, k, 3)
        return np.where(valid[..., None], x1[:, None, :] - at_capture, 0.0)

    def _tick_of(self, observation: _Observation) -> int:
        """The tick at (or just before) an observation's capture."""
        return max(0, int((observation.stamp_ns - self.start_ns) // self._tick_ns))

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
            model = self.settings.camera_model.for_observation(observation.noise)
            nominal = np.array(max(float((rotation.T @ (x1 - position))[2]), model.depth_min_m))
            measurement = measurement_information(
                observation.pixel,
                np.array(observation.depth_m),
                observation.intrinsics,
                model,
                observation.occluded,
                camera_rotation=rotation,
                camera_position=position,
                nominal_depth=nominal,
            )
            observation.measurement = measurement.point, measurement.information
            self._seen.append(observation)
        return observation.measurement

    def _forget_before(self, stamp_ns: int) -> None:
        for queue in self._observations.values():
            # Keep the newest observation at or before the cut: later ticks may still use it.
            index = bisect.bisect_right([o.stamp_ns for o in queue], stamp_ns) - 1
            if index > 0:
                del queue[:index]


def _rows(matrix: FloatArray) -> tuple[tuple[float, float, float], ...]:
    # Rounding in the batched solve leaves ~1e-19 asymmetry; the message demands symmetry.
    symmetric = 0.5 * (matrix + matrix.T)
    return tuple(tuple(row) for row in symmetric.tolist())  # type: ignore[return-value]


def phase_model_of(prior: Prior, settings: RepetitionSettings) -> PhaseModel | None:
    """The phase model an aligned repetition of ``prior`` follows; None on the clock or without a model."""
    if not settings.align or prior.x1 is None:
        return None
    return PhaseModel.from_model(prior.x1, prior.Q, settings.model.tick_s, settings.phase)


def compile_alignment(settings: RepetitionSettings) -> None:
    """Run the phase filter, the smoother, the model at a phase, its motion and the rest test once on a tiny
    model, so that their compiled kernels are loaded (or, on a first run, compiled) before a repetition needs
    them rather than in its first ticks."""
    tick_s = settings.model.tick_s
    x1 = np.linspace(0.0, 0.1, 51)[:, None] * np.ones(3)
    Q = np.broadcast_to(1e-4 * np.eye(3), (51, 3, 3))
    model = PhaseModel.from_model(x1, Q, tick_s, settings.phase)
    PhaseFilter(model).observe(0.05, x1[25], np.eye(3))
    aligned_model(model, x1, Q, np.array([0.0, 0.05]), x1[[0, 25]], np.array([np.eye(3)] * 2), 51, tick_s)
    model_at_phase(x1, Q, np.array([0.05]), np.array([0.01]), tick_s)
    motion_over_age(x1, np.array([0.05]), np.array([1.0]), np.array([[0.01]]), np.array([[True]]), tick_s)
    trailing_rest(x1[:5], np.array([np.eye(3)] * 5), settings.end.rest_radius_m)
