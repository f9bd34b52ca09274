"""The paper's experiment in one process: a fingertip on a table, an eye-in-hand RGB-D camera flying freely.

Everything but Zenoh and the robot is the lab's code. Each repetition is the
fusion service's (:class:`~laif.common.repetition.RepetitionFusion`: the tick
grid, the alignment, the end on the data clock, the training and the model
record the next repetition starts from); the camera's observations are built
as perception builds them (:func:`~laif.common.observation.seen_fingertip`)
from the simulated camera of :mod:`laif.common.scene` (the ZED 2 at HD720 as
an ideal pinhole, at the paper's detector rate of about 14 Hz); the camera is
steered by the viewpoint service's step (:func:`~laif.common.steering.steering_step`)
from the estimates fusion would publish. The robot is an ideal twist
integrator that keeps the camera inside the robot bridge's workspace (its
rule, :mod:`laif.common.workspace`, and its default box). The operator stops the first repetition when the person's
motion is over; later ones end on their data, as in the lab.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from laif.common.dmp import DMP
from laif.common.geometry import so3_exp
from laif.common.human import Demonstrator, HumanSettings, demonstrations
from laif.common.messages import CameraIntrinsics, CameraNoise, ModelRecord
from laif.common.model import Prior, prior_for, prior_from_record
from laif.common.noise import identify_camera_noise
from laif.common.observation import seen_fingertip
from laif.common.pose_history import PoseHistory
from laif.common.reference import (
    DEFAULT_STARTS,
    MIN_CAMERA_HEIGHT_M,
    PIVOT_M,
    WORKSPACE_LOWER_M,
    WORKSPACE_UPPER_M,
    ZED2_HD720_PINHOLE,
    CameraStart,
)
from laif.common.repetition import (
    CameraMount,
    EndReason,
    RepetitionFusion,
    RepetitionSettings,
    camera_pose_lookup,
)
from laif.common.scene import (
    DEPTH_HOLE_PROBABILITY,
    SIMULATED_NOISE,
    Sphere,
    TablePath,
    place_occluder,
    view_fingertip,
)
from laif.common.settings import ModelSettings
from laif.common.steering import SteeringSettings, Target, steering_step, target_of
from laif.common.viewpoint import ViewpointSettings
from laif.common.workspace import workspace_limit_twist
from laif.simulation.metrics import FloatArray, RepetitionReport, repetition_report

Experiment = Literal["no_occlusion", "occlusion"]
EXPERIMENTS: tuple[Experiment, ...] = ("no_occlusion", "occlusion")
CAMERA = "cam0"
SKILL = "table_curve"
#: The first tick's stamp: any positive time (the messages' stamps are UNIX nanoseconds).
START_NS = 1_000_000_000


@dataclass(frozen=True)
class Paper3DSettings:
    """Every parameter of the 3-D experiment (SI units).

    ``repetition`` is the fusion service's (its defaults are the lab's); its
    ``camera_model`` is the noise fusion and control assume without an
    identified one (the paper's 40 px, 0.3 m), ``camera_noise`` what the
    simulated camera really does. Before the first repetition the camera's
    noise is identified as a lab does it (:func:`identify_noise`, for
    ``identify_noise_s``; 0: not identified, fusion keeps ``camera_model``).
    """

    repetition: RepetitionSettings = field(
        default_factory=lambda: RepetitionSettings(cameras=[CameraMount(name=CAMERA)])
    )
    steering: SteeringSettings = field(default_factory=SteeringSettings)
    control: ViewpointSettings = field(default_factory=ViewpointSettings)
    path: TablePath = field(default_factory=TablePath)
    observation_period_s: float = 0.072
    # Fusion's publish_every_ticks: how often the camera gets a new estimate (and its phase).
    estimate_every_ticks: int = 10
    intrinsics: CameraIntrinsics = ZED2_HD720_PINHOLE
    camera_noise: CameraNoise = SIMULATED_NOISE
    depth_hole_probability: float = DEPTH_HOLE_PROBABILITY
    identify_noise_s: float = 5.0
    starts: tuple[CameraStart, ...] = DEFAULT_STARTS
    # The robot bridge's workspace (its [limits] defaults).
    min_camera_height_m: float = MIN_CAMERA_HEIGHT_M
    workspace_lower_m: tuple[float, float, float] = WORKSPACE_LOWER_M
    workspace_upper_m: tuple[float, float, float] = WORKSPACE_UPPER_M
    occluder_radius_m: float = 0.035
    occluder_offset_m: float = 0.12
    human: HumanSettings = field(default_factory=HumanSettings)

    @classmethod
    def paper_assumptions(cls, **overrides: Any) -> Paper3DSettings:
        """The paper's model of the person and the camera, this implementation's method otherwise: a person who
        repeats exactly (no spread: ``Q = P + Q_fit``), the assumed noise (none identified), on the clock. The
        paper's claims (Theorem 1, the active camera's det P against the fixed one's, Fig. 3) are stated there."""
        assumed = cls(identify_noise_s=0.0)
        return replace(assumed.with_repetition(model=ModelSettings(person_spread="none"), align=False), **overrides)

    @classmethod
    def paper(cls, **overrides: Any) -> Paper3DSettings:
        """The reference's options on the paper's assumptions: eq. (11) gradient of det P with ka = 5e4,
        ``iQ = (i-1)P``."""
        paper = cls.paper_assumptions(control=ViewpointSettings(gain=1e5, objective="det", gradient="paper"))
        return replace(paper.with_repetition(model=ModelSettings(rule="paper", person_spread="none")), **overrides)

    def with_repetition(self, **updates: Any) -> Paper3DSettings:
        """These settings with some of the repetition's (``align``, ``model``, ``phase`` ...) replaced."""
        return replace(self, repetition=self.repetition.model_copy(update=updates))

    def matched_noise(self) -> Paper3DSettings:
        """The same settings with a simulated camera that draws from the noise model fusion assumes without an
        identified one (``camera_model``: the paper's 40 px, 0.3 m): where NEES can show consistency."""
        model = self.repetition.camera_model
        return replace(
            self,
            camera_noise=CameraNoise(
                sigma_u_px=model.sigma_u_px, sigma_v_px=model.sigma_v_px, sigma_depth_m=model.sigma_depth_m
            ),
        )

    def start(self, rep: int) -> CameraStart:
        return self.starts[(rep - 1) % len(self.starts)]


@dataclass
class Paper3DRepetition:
    """What one repetition produced (for the table, the figures and the tests), on its own ticks.

    ``estimate_m`` and ``P`` are the live estimate (what fusion published at each tick), ``prediction_m`` and
    ``Q`` the model it was fused with there, ``phase_s`` the phase map training used; ``record`` is the
    trained model the next repetition starts from (``P_reference``: its covariance on the reference ticks).
    """

    report: RepetitionReport
    rms_error_occluded_m: float | None
    t_s: FloatArray
    truth_m: FloatArray
    prediction_m: FloatArray
    estimate_m: FloatArray
    P: FloatArray
    Q: FloatArray
    camera_position_m: FloatArray
    hidden: FloatArray
    phase_s: FloatArray
    end_reason: EndReason | None
    motion_end_s: float | None
    record: ModelRecord
    P_reference: FloatArray
    goal_error_m: float


@dataclass
class _Run:
    """One repetition through the pipeline: its fusion and what the simulation saw, per tick."""

    fusion: RepetitionFusion
    record: ModelRecord
    truth: FloatArray
    camera: FloatArray
    hidden: FloatArray
    rotation_total_rad: float


def identify_noise(settings: Paper3DSettings, fingertip: FloatArray, rng: np.random.Generator) -> CameraNoise | None:
    """The simulated camera's noise identified as a lab identifies a real one (:mod:`laif.common.noise`): the
    camera at the first start configuration sees the fingertip held still at ``fingertip`` (3,) for
    ``identify_noise_s`` at the detector's rate (None when that is 0)."""
    if settings.identify_noise_s <= 0:
        return None
    position, rotation = settings.start(1).pose(np.asarray(PIVOT_M))
    observations = []
    for seq, t in enumerate(np.arange(0.0, settings.identify_noise_s, settings.observation_period_s)):
        view = view_fingertip(
            fingertip,
            position,
            rotation,
            settings.intrinsics,
            settings.camera_noise,
            rng,
            depth_hole_probability=settings.depth_hole_probability,
        )
        if view.pixel is not None:
            observations.append(
                seen_fingertip(
                    (float(view.pixel[0]), float(view.pixel[1])),
                    view.depth_m,
                    settings.intrinsics,
                    stamp_ns=START_NS + int(t * 1e9),
                    camera=CAMERA,
                    seq=seq,
                )
            )
    return identify_camera_noise(observations).noise


def run_repetition(
    settings: Paper3DSettings,
    rep: int,
    demonstration: Demonstrator,
    prior: Prior,
    occluder: Sphere | None,
    active: bool,
    rng: np.random.Generator,
    noise: CameraNoise | None = None,
    history: Sequence[ModelRecord] = (),
) -> _Run:
    """One repetition against ``prior``, through the lab's pipeline, from the start configuration of ``rep``
    (of repetition 1 with the fixed camera).

    The simulation plays the cell: every tick the robot state (the camera pose) reaches fusion's pose lookup,
    every ``observation_period_s`` a frame of the simulated camera arrives as an observation, fusion fuses up to
    the tick every ``estimate_every_ticks`` and the camera steers by its newest estimate. It ends where the
    repetition's data end it, or where the operator stops the first one (no model to tell its end): at the end
    of the person's motion. The observations carry the camera's identified ``noise`` (None: none);
    ``history`` holds the previous repetitions' records.
    """
    s = settings.repetition
    pivot = np.asarray(PIVOT_M)
    dt = s.model.tick_s
    tick_ns = int(round(dt * 1e9))
    robot = PoseHistory(capacity=1 << 20)
    fusion = RepetitionFusion(START_NS, prior, s, camera_pose_lookup(s.cameras, robot))
    operator_stop_s = demonstration.duration_s if prior.x1 is None else None
    limit = int(fusion.max_duration_s / dt) + 1
    t = np.arange(limit) * dt
    truth = demonstration.position(t)
    position, rotation = settings.start(1 if not active else rep).pose(pivot)
    every = max(1, int(round(settings.observation_period_s / dt)))
    box_lower, box_upper = np.array(settings.workspace_lower_m), np.array(settings.workspace_upper_m)
    camera, hidden = np.empty((limit, 3)), np.zeros(limit, dtype=bool)
    target: Target | None = None
    estimate = None
    rotation_total, seq, k = 0.0, 0, 0
    for k in range(limit):
        stamp = START_NS + k * tick_ns
        robot.add_rotation(stamp, position, rotation)
        camera[k] = position
        if k % every == 0:
            view = view_fingertip(
                truth[k],
                position,
                rotation,
                settings.intrinsics,
                settings.camera_noise,
                rng,
                occluder,
                settings.depth_hole_probability,
            )
            hidden[k] = view.hidden
            if view.pixel is not None:
                observation = seen_fingertip(
                    (float(view.pixel[0]), float(view.pixel[1])),
                    view.depth_m,
                    settings.intrinsics,
                    stamp_ns=stamp,
                    frame_id=f"{CAMERA}_optical",
                    camera=CAMERA,
                    seq=seq,
                    occluded=view.occluded,
                    noise=noise,
                )
                seq += 1
                fusion.add(observation)
                target = target_of(observation, position, rotation, s.camera_model) or target
        if k % settings.estimate_every_ticks == 0 or fusion.ticks == 0:
            fusion.advance(stamp)
            estimate = fusion.estimate(SKILL, rep)
        if fusion.end_tick is not None or (operator_stop_s is not None and k * dt >= operator_stop_s):
            break
        if not active or target is None or (stamp - target.stamp_ns) / 1e9 > settings.steering.max_observation_age_s:
            continue
        try:
            step, _ = steering_step(
                prior,
                START_NS,
                estimate,
                target,
                stamp,
                position,
                rotation,
                pivot,
                s.camera_model,
                settings.control,
                dt,
                settings.steering,
            )
        except ValueError:  # the target is behind the camera: no twist
            continue
        twist = workspace_limit_twist(
            position, np.concatenate([step.v, step.omega]), settings.min_camera_height_m, box_lower, box_upper, dt
        ).value
        position = position + twist[:3] * dt
        rotation = so3_exp(twist[3:] * dt) @ rotation
        rotation_total += float(np.linalg.norm(twist[3:])) * dt
    stop_ns = START_NS + k * tick_ns if fusion.end_tick is None else fusion.tick_stamp_ns(fusion.end_tick)
    fusion.advance(stop_ns)
    n = fusion.ticks
    record = fusion.training_record(SKILL, rep, stop_ns, s.dmp, history)
    return _Run(fusion, record, truth[:n], camera[:n], hidden[:n], rotation_total)


def simulate_paper3d(
    repetitions: int,
    experiment: Experiment,
    settings: Paper3DSettings | None = None,
    active: bool = True,
    seed: int = 0,
    people: Sequence[Demonstrator] | None = None,
) -> list[Paper3DRepetition]:
    """Run one experiment for ``repetitions`` repetitions; deterministic for a seed.

    The person repeating the motion is ``settings.human`` unless ``people`` gives each repetition's
    demonstration. Each repetition starts from the model the previous one trained (the first from none).
    """
    settings = settings or Paper3DSettings()
    rng = np.random.default_rng(seed)
    if people is None:
        people = demonstrations(settings.path, settings.human, repetitions, np.random.default_rng([seed, 1]))
    elif len(people) < repetitions:
        raise ValueError(f"{len(people)} demonstrations for {repetitions} repetitions")
    model_settings = settings.repetition.model
    occluder = (
        place_occluder(settings.path, settings.start(1), settings.occluder_radius_m, settings.occluder_offset_m)
        if experiment == "occlusion"
        else None
    )
    prior = prior_for(None, model_settings)
    noise = identify_noise(settings, people[0].position(np.array([-1.0]))[0], rng)
    occluded_phase: tuple[float, float] | None = None
    results: list[Paper3DRepetition] = []
    for rep, person in enumerate(people[:repetitions], start=1):
        run = run_repetition(settings, rep, person, prior, occluder, active, rng, noise, [r.record for r in results])
        trace = run.fusion.trace()
        # The phase map training used (smoothed over the whole repetition); on the clock, the tick's time.
        phase = np.asarray(run.record.phase_map_s) if run.record.phase_map_s else trace.t_s
        if occluder is not None and occluded_phase is None:
            occluded_phase = occluded_stretch(run.hidden, phase)
        report = repetition_report(rep, trace.estimate_m, trace.P_m2, run.truth, run.rotation_total_rad)
        occluded_rms = None
        if occluded_phase is not None:
            true_phase = person.reference_time(trace.t_s)
            segment = (true_phase >= occluded_phase[0]) & (true_phase <= occluded_phase[1])
            if segment.any():
                error = trace.estimate_m[segment] - run.truth[segment]
                occluded_rms = float(np.sqrt(np.mean(np.sum(error**2, axis=1))))
        goal = DMP.from_record(run.record.dmp).goal
        goal_error = float(np.linalg.norm(goal - person.position(np.array([1e9]))[0]))
        results.append(
            Paper3DRepetition(
                report,
                occluded_rms,
                trace.t_s,
                run.truth,
                trace.prediction_m,
                trace.estimate_m,
                trace.P_m2,
                trace.Q_m2,
                run.camera,
                run.hidden,
                phase,
                run.fusion.end_reason,
                run.fusion.motion_end_s,
                run.record,
                np.asarray(run.record.covariances_m2, dtype=float),
                goal_error,
            )
        )
        prior = prior_from_record(run.record, model_settings)
    return results


def occluded_stretch(hidden_frames: FloatArray, phase_s: FloatArray) -> tuple[float, float] | None:
    """The phases (s) between the first and last frame of a repetition in which the occluder hid the
    fingertip, or None if it never did."""
    frames = np.flatnonzero(hidden_frames)
    return (float(phase_s[frames[0]]), float(phase_s[frames[-1]])) if frames.size else None
