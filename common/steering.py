"""What the camera steers by: the newest observed fingertip and the model at the robot state's phase.

The viewpoint service and the offline study steer with the same step
(:func:`steering_step`): the control law of :mod:`laif.common.viewpoint` at
the newest observation's point, with the running repetition's ``Q`` at the
robot state.

``Q`` at the estimated phase: a person never repeats at the same pace, so tick
k of the running repetition is not the model's tick k. Fusion estimates live
where in the model the repetition is and publishes it in its estimates
(``phase_s``, ``phase_std_s``, ``phase_rate``). While the newest estimate of
the running repetition has a phase and is fresh (within ``max_estimate_age_s``
of the robot state), the Q of a robot state stamped ``s`` is the model's at
``phase_s + phase_rate (s - estimate stamp)`` (clamped to the model's range;
a missing rate counts as 1), widened by the phase's spread
(:func:`laif.common.alignment.model_at_phase`). Without one (fusion does not
align, or its estimates stopped) Q is taken on the clock, the model's tick
``(s - start) / tick_s``. In the first repetition there is no model and Q is
``sigma0^2 I`` either way.

Observations without depth: perception still reports the fingertip's pixel,
and fusion fuses its ray. The control law needs a point (its camera-frame
position sets the measurement covariance), and the ray fixes all of it but
the distance: the camera steers at the point of the ray (through the
undistorted pixel, from the camera pose at capture) closest to the best guess
of the fingertip at that time: the model's prediction x1 at the
observation's phase or tick; in the first repetition, without a model, the
newest fused estimate of the repetition (when fresh); else at
``camera_model.nominal_depth_m`` along the optical axis.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from laif.common.alignment import model_at_phase
from laif.common.covariance import CovarianceSettings, viewing_ray
from laif.common.geometry import FloatArray
from laif.common.messages import CameraIntrinsics, CameraNoise, FingertipObservation, FusionEstimate
from laif.common.model import Prior
from laif.common.viewpoint import ViewpointResult, ViewpointSettings, viewpoint_step

QSource = Literal["phase", "clock", "first_repetition"]


class SteeringSettings(BaseModel):
    """How old the inputs of a steering step may be (the viewpoint service's top-level fields)."""

    model_config = ConfigDict(extra="forbid")

    max_observation_age_s: float = Field(default=0.3, gt=0, description="No twist from an older observation.")
    max_estimate_age_s: float = Field(
        default=0.3,
        gt=0,
        description="Q is taken at the phase of fusion's newest estimate while it is at most this far from the "
        "robot state's stamp (fusion runs ~30-60 ms behind real time), else on the clock. It also "
        "bounds the age of the fused position that places a ray-only observation in repetition 1.",
    )


@dataclass(frozen=True)
class Ray:
    """The viewing ray of an observation without depth, world frame.

    ``origin`` (3,) is the camera position at capture, ``direction`` (3,) the
    unit ray; ``min_range_m`` is the distance along it where the depth (along
    the optical axis) reaches the camera model's ``depth_min_m``, and
    ``nominal_range_m`` where it reaches ``nominal_depth_m``.
    """

    origin: FloatArray
    direction: FloatArray
    min_range_m: float
    nominal_range_m: float

    def closest_to(self, point: FloatArray) -> FloatArray:
        """The point of the ray closest to ``point`` (3,), no nearer than ``min_range_m`` -> (3,)."""
        distance = max(float(self.direction @ (np.asarray(point, dtype=float) - self.origin)), self.min_range_m)
        return self.origin + distance * self.direction

    def nominal(self) -> FloatArray:
        """The ray's point at the nominal depth -> (3,)."""
        return self.origin + self.nominal_range_m * self.direction


def observation_ray(
    observation: FingertipObservation, position: FloatArray, rotation: FloatArray, settings: CovarianceSettings
) -> Ray | None:
    """The world-frame ray of a fingertip seen without depth from the camera pose ``(position, rotation)``.

    The pixel is already undistorted (perception publishes it so); its ray is
    :func:`laif.common.covariance.viewing_ray` with the observation's
    intrinsics, or the observation's ``ray_camera`` when it has no pixel.
    None when neither is given or the ray does not point forward.
    """
    if observation.pixel_uv_px is not None:
        ray_camera = viewing_ray(np.array(observation.pixel_uv_px, dtype=float), observation.intrinsics)
    elif observation.ray_camera is not None:
        ray_camera = np.array(observation.ray_camera, dtype=float)
        ray_camera /= np.linalg.norm(ray_camera)
    else:
        return None
    if not ray_camera[2] > 0.0:
        return None
    return Ray(
        np.asarray(position, dtype=float),
        rotation @ ray_camera,
        settings.depth_min_m / ray_camera[2],
        settings.nominal_depth_m / ray_camera[2],
    )


@dataclass(frozen=True)
class Target:
    """The newest observed fingertip, in the world frame: its point, or only its ray when the depth is missing."""

    stamp_ns: int
    point: FloatArray | None
    occluded: bool
    intrinsics: CameraIntrinsics
    ray: Ray | None = None
    noise: CameraNoise | None = None  # the camera's identified noise, if the observation carried it

    def point_near(self, guess: FloatArray | None) -> FloatArray:
        """The observed point; of a ray, its point closest to ``guess`` (3,), or at the nominal depth."""
        if self.point is not None:
            return self.point
        assert self.ray is not None
        return self.ray.nominal() if guess is None else self.ray.closest_to(guess)


def target_of(
    observation: FingertipObservation, position: FloatArray, rotation: FloatArray, camera_model: CovarianceSettings
) -> Target | None:
    """The target of an observation seen from the camera pose ``(position (3,), rotation (3, 3))`` at its capture;
    None when the frame shows no fingertip or its ray does not point forward."""
    if observation.point_camera_m is not None:
        return Target(
            observation.stamp_ns,
            position + rotation @ np.array(observation.point_camera_m),
            observation.occluded,
            observation.intrinsics,
            noise=observation.noise,
        )
    if not observation.hand_detected:
        return None
    ray = observation_ray(observation, position, rotation, camera_model)
    return (
        None
        if ray is None
        else Target(observation.stamp_ns, None, observation.occluded, observation.intrinsics, ray, observation.noise)
    )


def steering_prior(
    prior: Prior,
    start_ns: int,
    estimate: FusionEstimate | None,
    state_ns: int,
    observation_ns: int,
    tick_s: float,
    max_estimate_age_s: float,
) -> tuple[FloatArray, FloatArray | None, QSource]:
    """Q (3, 3) at the robot state, x1 (3,) at the observation (None without a model) and what placed them.

    At the newest estimate's phase, extrapolated at its rate, while it is fresh (see the module docstring);
    else on the clock since the repetition's start.
    """
    if prior.x1 is None:
        return prior.Q[0], None, "first_repetition"
    if (
        estimate is not None
        and estimate.phase_s is not None
        and abs(state_ns - estimate.stamp_ns) / 1e9 <= max_estimate_age_s
    ):
        rate = 1.0 if estimate.phase_rate is None else estimate.phase_rate
        since_s = (np.array([state_ns, observation_ns], dtype=np.int64) - estimate.stamp_ns) / 1e9
        phase = np.clip(estimate.phase_s + rate * since_s, 0.0, (prior.Q.shape[0] - 1) * tick_s)
        std = np.full(2, estimate.phase_std_s or 0.0)
        x1, Q = model_at_phase(prior.x1, prior.Q, phase, std, tick_s)
        return Q[0], x1[1], "phase"
    state_tick = max(0, int((state_ns - start_ns) / 1e9 / tick_s))
    observation_tick = max(0, int((observation_ns - start_ns) / 1e9 / tick_s))
    return prior.covariance(np.array([state_tick]))[0], prior.prediction(observation_tick), "clock"


def steering_step(
    prior: Prior,
    start_ns: int,
    estimate: FusionEstimate | None,
    target: Target,
    state_ns: int,
    position: FloatArray,
    rotation: FloatArray,
    pivot: FloatArray,
    camera_model: CovarianceSettings,
    control: ViewpointSettings,
    tick_s: float,
    settings: SteeringSettings,
) -> tuple[ViewpointResult, QSource]:
    """The control law's twist for a robot state stamped ``state_ns`` with camera pose ``(position (3,), rotation
    (3, 3))``, steering at ``target`` with the running repetition's ``prior`` and fusion's newest ``estimate`` of
    it (None: none yet), with the camera model fusion uses for the target's observation.

    Raises
    ------
    ValueError
        When the target is behind the camera (no twist).
    """
    Q, x1, source = steering_prior(
        prior, start_ns, estimate, state_ns, target.stamp_ns, tick_s, settings.max_estimate_age_s
    )
    guess = x1
    if (
        guess is None
        and estimate is not None
        and abs(target.stamp_ns - estimate.stamp_ns) / 1e9 <= settings.max_estimate_age_s
    ):
        guess = np.array(estimate.position_m)
    step = viewpoint_step(
        Q,
        rotation,
        position,
        pivot,
        camera_model.for_observation(target.noise),
        target.point_near(guess),
        target.occluded,
        control,
        target.intrinsics,
    )
    return step, source
