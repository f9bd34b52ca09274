"""The viewpoint service: the active-perception control law of SPEC section 2 over Zenoh.

When an observation arrives it computes, from it, the newest camera pose and
the running repetition's Q, the camera twist that descends det P (or log det P)
and publishes it at once (the bridge applies it at its next cycle). Every robot
state computes it again from the newest inputs: the camera pose and fusion's
estimate move between observations (behind an occluder, for seconds), so a twist
kept from the last observation would steer on stale ones. Outside a repetition,
or when the observation or the state is too old, the twist is zero. In passive
mode it publishes nothing.

How it steers (Q at the estimated phase, observations without depth) is
:mod:`laif.common.steering`, which the offline study runs too. The status
counts the steps by where their Q came from (``steps_on_phase``,
``steps_on_clock``, ``steps_first_repetition``) and the observations without
depth (``ray_only_observations``).

Readiness: the service is ready (its liveliness token appears) once the first
robot state has arrived: without one it has no camera pose to steer from.

Fusion's liveliness: the running repetition belongs to the fusion service. The
moment fusion's token ``laif/<cell>/alive/fusion`` disappears (it stopped,
crashed or lost its link), the repetition is over for the viewpoint too: it
stops steering and publishes a zero twist at once, instead of steering on
until a restarted fusion reports the repetition aborted.
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any, ClassVar

import numpy as np
import zenoh
from pydantic import Field

from laif.common import keys
from laif.common.bus import QueryFailed, RateLimitedLog
from laif.common.covariance import CovarianceSettings
from laif.common.geometry import quat_wxyz_to_matrix
from laif.common.messages import (
    CameraTwistCommand,
    FingertipObservation,
    FusionEstimate,
    ModelRecord,
    RepetitionEvent,
    RobotState,
)
from laif.common.model import Prior, first_prior, prior_from_record
from laif.common.pose_history import PoseHistory
from laif.common.reference import PIVOT_M
from laif.common.service import Service, ServiceSettings
from laif.common.settings import ModelSettings
from laif.common.stamps import DEFAULT_MAX_STAMP_OFFSET_S, stamp_problem
from laif.common.steering import QSource, SteeringSettings, Target, steering_step, target_of
from laif.common.viewpoint import ViewpointSettings


class ViewpointServiceSettings(ServiceSettings, SteeringSettings):
    """Settings of ``laif viewpoint`` (TOML file plus ``LAIF_VIEWPOINT__...`` environment overrides); the input
    ages of a steering step are :class:`~laif.common.steering.SteeringSettings`', inherited as top-level fields."""

    skill: str = Field(default="default", pattern=r"^[A-Za-z0-9_.\-]+$")
    camera: str = Field(default="camera", pattern=r"^[A-Za-z0-9_.\-]+$", description="The eye-in-hand camera.")
    passive: bool = Field(default=False, description="Publish nothing (a fixed camera, for comparisons).")
    control: ViewpointSettings = Field(default_factory=ViewpointSettings)
    pivot_m: tuple[float, float, float] = Field(default=PIVOT_M, description="The pivot p_c the camera turns about.")
    camera_model: CovarianceSettings = Field(default_factory=CovarianceSettings)
    model: ModelSettings = Field(
        default_factory=ModelSettings,
        description="How Q is rebuilt from a model record before version 3 and in the first repetition; a "
        "version 3 record carries fusion's own, which it uses.",
    )
    max_state_age_s: float = Field(default=0.05, gt=0)
    max_future_stamp_s: float = Field(
        default=DEFAULT_MAX_STAMP_OFFSET_S,
        gt=0,
        le=60.0,
        description="An observation stamped further than this ahead of this host's clock is refused and counted "
        "(future_observations), as the robot bridge refuses commands (laif.common.stamps).",
    )
    max_observation_gap_s: float | None = Field(
        default=None,
        gt=0,
        description="Zero twist when no observation of the camera has *arrived* for this long (this host's "
        "monotonic clock: immune to latency and clock offset). It bounds the motion after a lost "
        "link to the camera's host; set it above the observation period plus jitter. None: off.",
    )


#: (linear m/s, angular rad/s, stamp of the observation it was computed from; 0: none).
Twist = tuple[tuple[float, float, float], tuple[float, float, float], int]
ZERO_TWIST: Twist = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0)

_STEP_COUNTERS: dict[QSource, str] = {
    "phase": "steps_on_phase",
    "clock": "steps_on_clock",
    "first_repetition": "steps_first_repetition",
}


class ViewpointService(Service[ViewpointServiceSettings]):
    name: ClassVar[str] = keys.Service.VIEWPOINT
    settings_model = ViewpointServiceSettings
    # Ready on the first robot state (see the module docstring), not when start() returns.
    ready_on_start: ClassVar[bool] = False

    def start(self) -> None:
        s, cell = self.settings, self.settings.cell
        self._warn = RateLimitedLog(self.logger)
        self.pivot = np.array(s.pivot_m)
        self.poses = PoseHistory()
        self.lock = threading.Lock()
        self.prior: Prior | None = None
        self.start_ns = 0
        self.repetition = 0  # the running one's number (with prior and start_ns)
        self.target: Target | None = None
        self.estimate: FusionEstimate | None = None  # fusion's newest estimate of this skill (any repetition)
        self.last_q_source: QSource | None = None
        self.robot_state: RobotState | None = None  # the newest: the camera pose to steer from
        # Each event carries the fusion epoch it arrived in: one of a fusion that has gone since starts nothing.
        self.events: queue.Queue[tuple[int, RepetitionEvent]] = queue.Queue()
        self.fusion_epoch = 0  # incremented whenever fusion's liveliness token disappears
        # Held from a twist's computation check to its publication and by the loss of fusion: no twist computed
        # before fusion went away is published after the zero twist that says so.
        self.publish_lock = threading.Lock()
        self.fusion_alive: bool | None = None  # None: not seen yet
        self.step_us: list[float] = []
        self.last_arrival_s: float | None = None  # time.monotonic() of the newest observation's arrival
        self.twist_pub = None if s.passive else self.bus.publisher(keys.TWIST.key(cell), drop_when_congested=True)
        self.bus.subscribe(
            keys.REPETITION_EVENT.key(cell), RepetitionEvent, lambda event: self.events.put((self.fusion_epoch, event))
        )
        self.bus.subscribe(keys.FINGERTIP.key(cell, camera=s.camera), FingertipObservation, self._on_observation)
        self.bus.subscribe(keys.ESTIMATE.key(cell), FusionEstimate, self._on_estimate)
        self.bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, self._on_state)
        # history: a fusion that is already alive is reported at once.
        self.bus.liveliness_subscriber(keys.ALIVE.key(cell, service=keys.Service.FUSION), self._on_fusion_liveliness)

    def _on_fusion_liveliness(self, sample: zenoh.Sample) -> None:
        """Fusion's token appeared or disappeared (Zenoh's thread)."""
        try:
            if sample.kind != zenoh.SampleKind.DELETE:
                self.fusion_alive = True
                self.logger.info("the fusion service is alive")
                return
            with self.publish_lock:
                with self.lock:
                    self.fusion_epoch += 1
                    steering, self.prior = self.prior is not None, None
                    self.fusion_alive = False
                self._publish_zero()
            self.bus.counters.add("fusion_lost")
            if steering:
                self.logger.warning(
                    "the fusion service's liveliness token disappeared during a repetition: the camera stops"
                )
            else:
                self.logger.warning("the fusion service's liveliness token disappeared")
        except Exception:  # never let a bug here kill Zenoh's delivery thread
            self.bus.counters.add("handler_errors")
            self.logger.exception("handling fusion's liveliness failed")

    def _publish_zero(self) -> None:
        """A zero twist now, without waiting for the next robot state."""
        if self.twist_pub is not None:
            self._put_twist(*ZERO_TWIST)

    def _put_twist(
        self, linear: tuple[float, float, float], angular: tuple[float, float, float], source_stamp_ns: int
    ) -> None:
        assert self.twist_pub is not None
        self.twist_pub.put(
            CameraTwistCommand(
                stamp_ns=time.time_ns(),
                frame_id="base",
                linear_m_s=linear,
                angular_rad_s=angular,
                source_stamp_ns=source_stamp_ns,
            )
        )

    def run(self, stop: threading.Event) -> None:
        # Model fetches are queries: they run here, never in a Zenoh callback.
        while not stop.is_set():
            try:
                epoch, event = self.events.get(timeout=0.05)
            except queue.Empty:
                continue
            self._on_event(event, epoch)

    def _on_event(self, event: RepetitionEvent, epoch: int) -> None:
        if event.skill != self.settings.skill:
            return
        if event.event != "started":
            with self.lock:
                self.prior = None
            return
        prior = first_prior(self.settings.model)
        if event.repetition > 1:
            key = keys.MODEL.key(self.settings.cell, skill=event.skill, repetition=event.repetition - 1)
            try:
                [record] = self.bus.query(key, ModelRecord, timeout_s=5.0)
                prior = prior_from_record(record, self.settings.model)
            except (QueryFailed, ValueError) as exc:
                # Without Q(t) there is nothing to steer by: keep the camera still for this repetition.
                self.logger.error(
                    "repetition %d: cannot use the previous model (%s); camera stays still", event.repetition, exc
                )
                return
        with self.lock:
            if epoch != self.fusion_epoch:
                # The fusion that started it went away while the event waited or the model was fetched.
                self.logger.warning(
                    "repetition %d: the fusion service that started it is gone; camera stays still", event.repetition
                )
                return
            self.prior, self.start_ns, self.repetition = prior, event.stamp_ns, event.repetition
        self.logger.info(
            "repetition %d started: steering with %s",
            event.repetition,
            "Q = sigma0^2 I" if event.repetition == 1 else f"the model of repetition {event.repetition - 1}",
        )

    def _on_estimate(self, estimate: FusionEstimate) -> None:
        if estimate.skill != self.settings.skill:
            return
        with self.lock:
            self.estimate = estimate

    def _on_observation(self, observation: FingertipObservation) -> None:
        problem = stamp_problem(
            observation.stamp_ns, self.settings.max_future_stamp_s, "max_future_stamp_s", future_only=True
        )
        if problem is not None:  # a wrong clock: its target would steer with a pose from the future
            self.bus.counters.add("future_observations")
            self._warn.warning("observation-stamp", f"refused an observation: {problem}")
            return
        self.last_arrival_s = time.monotonic()
        ray_only = observation.point_camera_m is None
        if ray_only and not (
            observation.hand_detected and (observation.pixel_uv_px is not None or observation.ray_camera is not None)
        ):
            return  # no fingertip in this frame: the previous target stands until it is stale
        pose = self.poses.at(observation.stamp_ns)
        if pose is None:
            self.bus.counters.add("observation_without_pose")
            return
        target = target_of(observation, *pose, self.settings.camera_model)
        if target is None:
            self.bus.counters.add("ray_behind_camera")
            return
        if ray_only:
            self.bus.counters.add("ray_only_observations")
        with self.lock:
            self.target = target
        self._steer()

    def _on_state(self, state: RobotState) -> None:
        self.poses.add(state.stamp_ns, np.array(state.camera_position_m), np.array(state.camera_quat_wxyz))
        self.robot_state = state
        if not self.ready.is_set():
            self.mark_ready()  # a camera pose to steer from: the service can do its job now
        self._steer()

    def _steer(self) -> None:
        """The twist from the newest observation, state and estimate, published at once."""
        state = self.robot_state
        if self.twist_pub is None or state is None:
            return
        started = time.perf_counter()
        epoch = self.fusion_epoch
        twist = self._twist(state, time.time_ns())
        self._publish(twist, epoch)
        self.step_us.append((time.perf_counter() - started) * 1e6)
        del self.step_us[:-5000]

    def _publish(self, twist: Twist, epoch: int) -> None:
        with self.publish_lock:
            if self.fusion_epoch != epoch:  # fusion went away meanwhile: its zero twist stands
                self._publish_zero()
            else:
                self._put_twist(*twist)

    def _inputs_fresh(self, state: RobotState, now_ns: int) -> bool:
        """Whether a repetition runs with an observation to steer by and neither it nor ``state`` is stale."""
        with self.lock:
            running, target = self.prior is not None, self.target
        if not running or target is None:
            return False
        if (now_ns - state.stamp_ns) / 1e9 > self.settings.max_state_age_s:
            self.bus.counters.add("stale_state")
            return False
        if (now_ns - target.stamp_ns) / 1e9 > self.settings.max_observation_age_s:
            self.bus.counters.add("stale_observation")
            return False
        gap = self.settings.max_observation_gap_s
        if gap is not None and (self.last_arrival_s is None or time.monotonic() - self.last_arrival_s > gap):
            self.bus.counters.add("observation_gap")
            return False
        return True

    def _twist(self, state: RobotState, now_ns: int) -> Twist:
        """(linear, angular, source observation stamp); zero when not running or the inputs are stale."""
        if not self._inputs_fresh(state, now_ns):
            return ZERO_TWIST
        with self.lock:
            prior, start_ns, repetition, target = self.prior, self.start_ns, self.repetition, self.target
            estimate = self.estimate
        if prior is None or target is None:  # the repetition ended meanwhile
            return ZERO_TWIST
        if estimate is not None and (estimate.repetition != repetition or estimate.stamp_ns < start_ns):
            estimate = None  # another repetition's
        rotation = quat_wxyz_to_matrix(np.array(state.camera_quat_wxyz))
        try:
            step, source = steering_step(
                prior,
                start_ns,
                estimate,
                target,
                state.stamp_ns,
                np.array(state.camera_position_m),
                rotation,
                self.pivot,
                self.settings.camera_model,
                self.settings.control,
                prior.tick_s,
                self.settings,
            )
        except ValueError as exc:  # e.g. the point is behind the camera
            self.bus.counters.add("step_errors")
            self.logger.debug("no twist: %s", exc)
            return ZERO_TWIST
        self.last_q_source = source
        self.bus.counters.add(_STEP_COUNTERS[source])
        return tuple(step.v.tolist()), tuple(np.asarray(step.omega).tolist()), target.stamp_ns  # type: ignore[return-value]

    def status_details(self) -> dict[str, Any]:
        steps = np.array(self.step_us) if self.step_us else np.zeros(1)
        with self.lock:
            running = self.prior is not None
            target, estimate = self.target, self.estimate
        arrival = self.last_arrival_s
        return {
            "passive": self.settings.passive,
            "steering": running,
            "fusion_alive": self.fusion_alive,
            "step_us_p50": float(np.percentile(steps, 50)),
            "step_us_p99": float(np.percentile(steps, 99)),
            # Capture age of the observation steered by (includes latency and any clock offset between the
            # hosts) and time since any observation arrived (a lost link to the camera's host shows here).
            "observation_age_s": None if target is None else (time.time_ns() - target.stamp_ns) / 1e9,
            "observation_gap_s": None if arrival is None else time.monotonic() - arrival,
            # Where the newest step's Q came from: "phase" (fusion's estimate), "clock" or "first_repetition".
            "q_source": self.last_q_source,
            # Fusion's newest estimate of the skill (any repetition): its stamp and phase (None: on the clock).
            "estimate_stamp_ns": None if estimate is None else estimate.stamp_ns,
            "estimate_phase_s": None if estimate is None else estimate.phase_s,
        }
