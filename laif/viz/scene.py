"""LAIF messages as a Foxglove scene: the one conversion behind ``laif viz`` and the exported recordings.

:class:`Scene` takes the pipeline's messages in arrival order (robot states,
observations, estimates, events, models, previews, ground truth) and returns
the Foxglove messages they produce (:class:`VizMessage`: a channel of
:mod:`laif.viz.topics` and its encoded payload). The live server logs them to
its WebSocket clients, the exporter writes them into an MCAP file; both get
the same bytes for the same input.

What is drawn (frames: ``base`` the world, the robot's ``joint1..6`` link
frames, ``tool0`` the flange, ``camera`` the optical frame):

- ``/tf``: base -> joint1 -> ... -> joint6 -> tool0 from the joint angles
  (pinocchio kinematics), tool0 -> camera from the state's measured camera
  pose (so the camera is where the robot says it is, hand-eye included).
- ``/robot``: each link as a cylinder from its joint to the next, in its own
  frame (constant: sent again every ``robot_period_s`` for clients that join).
- ``/paths``: per repetition the fused path p*(t) so far, the model's path
  x1 (the DMP of the previous repetition rolled out) and the ground truth.
- ``/ellipsoids``: P at p*, Q at x1 (at ``sigma_scale`` standard deviations,
  axes from the eigen-decomposition), Sigma of the newest observation in the
  camera frame, and a trail of P every ``trail_period_s``.
- ``/occluder``: each detected occluder with a depth as a sphere (camera frame).
- ``/camera/calibration`` and ``/camera/image``: the frustum and the preview.
- ``/metrics`` (:class:`VizMetrics`, JSON): det P, log det P, log det Q, NEES
  and the error against the ground truth when there is one.
- ``/events``: repetition events as log lines.

Rates: every channel but ``/metrics`` and ``/events`` is limited to its
``*_hz`` setting on the data's own clock (the stamps), so a live browser keeps
up and an exported file stays small; the limits are applied before a message
is built, so skipped messages cost nothing.
"""

from __future__ import annotations

import base64
import json
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin
from foxglove import Schema
from foxglove import messages as fg
from pydantic import BaseModel, ConfigDict, Field

from laif.common.covariance import CovarianceSettings, camera_covariance, viewing_ray
from laif.common.geometry import FloatArray, quat_wxyz_to_matrix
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
    RobotState,
)
from laif.common.model import prior_from_record
from laif.common.settings import ModelSettings
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.viz import topics
from laif.viz.topics import VizTopic

BASE_FRAME = "base"
FLANGE_FRAME = "tool0"
CAMERA_FRAME = "camera"


class SceneSettings(BaseModel):
    """What the view draws and how often (``[scene]`` of ``laif viz``'s settings)."""

    model_config = ConfigDict(extra="forbid")

    sigma_scale: float = Field(default=2.0, gt=0, description="Ellipsoids at this many standard deviations.")
    trail_period_s: float = Field(default=0.5, gt=0, description="A P ellipsoid is left on the path this often.")
    max_ellipsoid_m: float = Field(
        default=0.5,
        gt=0,
        description="Ellipsoid axes longer than this are drawn at this length (repetition 1's Q is 100 m wide).",
    )
    transforms_hz: float = Field(default=30.0, gt=0)
    paths_hz: float = Field(default=5.0, gt=0)
    ellipsoids_hz: float = Field(default=10.0, gt=0)
    occluder_hz: float = Field(default=5.0, gt=0)
    image_hz: float = Field(default=5.0, gt=0)
    calibration_period_s: float = Field(default=1.0, gt=0)
    robot_period_s: float = Field(default=1.0, gt=0)
    camera_model: CovarianceSettings = Field(
        default_factory=CovarianceSettings, description="The measurement noise model (as fusion's)."
    )


class VizMetrics(BaseModel):
    """The plottable per-tick numbers of ``/metrics`` (JSON; plot e.g. ``/metrics.log_det_p``)."""

    model_config = ConfigDict(extra="forbid")

    timestamp: dict[str, int] = Field(description="The tick's stamp, {sec, nsec}: Foxglove's time field.")
    skill: str
    repetition: int = Field(ge=1)
    tick: int = Field(ge=0)
    t_s: float
    det_p_m6: float = Field(description="det P, m^6.")
    log_det_p: float = Field(description="ln det P.")
    log_det_q: float = Field(description="ln det Q.")
    measurements: int = Field(ge=0)
    phase_s: float | None = None
    error_m: float | None = Field(default=None, description="|p* - ground truth| (simulation only).")
    nees: float | None = Field(default=None, description="(p* - truth)^T P^-1 (p* - truth) (simulation only).")


@dataclass(frozen=True)
class VizMessage:
    """One Foxglove message: its channel, its encoded payload and its time (ns since the UNIX epoch)."""

    topic: VizTopic
    data: bytes
    stamp_ns: int


def schema_of(topic: VizTopic) -> Schema:
    """The Foxglove schema of a channel: the SDK's protobuf schema, or :class:`VizMetrics`' JSON schema."""
    if topic is topics.METRICS:
        return Schema(
            name=topic.schema,
            encoding="jsonschema",
            data=json.dumps(VizMetrics.model_json_schema(), separators=(",", ":")).encode(),
        )
    return getattr(fg, topic.schema.removeprefix("foxglove.")).get_schema()


def message_encoding(topic: VizTopic) -> str:
    """``json`` for ``/metrics``, ``protobuf`` for the standard schemas."""
    return "json" if topic is topics.METRICS else "protobuf"


# -- small pure conversions -------------------------------------------------------------------------


def timestamp(stamp_ns: int) -> fg.Timestamp:
    return fg.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)


def vector3(v: FloatArray) -> fg.Vector3:
    return fg.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def quaternion(rotation: FloatArray) -> fg.Quaternion:
    """A rotation matrix (3, 3) as Foxglove's (x, y, z, w) quaternion."""
    x, y, z, w = pin.Quaternion(np.asarray(rotation, dtype=float)).coeffs()  # pinocchio stores (x, y, z, w)
    return fg.Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def pose(position: FloatArray, rotation: FloatArray | None = None) -> fg.Pose:
    return fg.Pose(position=vector3(position), orientation=quaternion(np.eye(3) if rotation is None else rotation))


def point(p: FloatArray) -> fg.Point3:
    return fg.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def ellipsoid_axes(covariance: FloatArray, sigma_scale: float, max_length_m: float) -> tuple[FloatArray, FloatArray]:
    """The ellipsoid ``x^T C^-1 x = sigma_scale^2`` of a covariance (3, 3).

    Returns
    -------
    rotation : (3, 3) array
        A proper rotation (det +1) whose columns are the principal axes.
    diameters : (3,) array
        ``2 sigma_scale sqrt(eigenvalue)`` along each column, at most ``max_length_m``.
    """
    eigenvalues, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    if np.linalg.det(vectors) < 0:
        vectors[:, 2] = -vectors[:, 2]
    diameters = 2.0 * sigma_scale * np.sqrt(np.maximum(eigenvalues, 0.0))
    return vectors, np.minimum(diameters, max_length_m)


def ellipsoid(
    center: FloatArray, covariance: FloatArray, color: fg.Color, settings: SceneSettings
) -> fg.SpherePrimitive:
    rotation, diameters = ellipsoid_axes(
        np.asarray(covariance, dtype=float), settings.sigma_scale, settings.max_ellipsoid_m
    )
    return fg.SpherePrimitive(pose=pose(center, rotation), size=vector3(diameters), color=color)


def cylinder_between(start: FloatArray, end: FloatArray, diameter_m: float, color: fg.Color) -> fg.CylinderPrimitive:
    """A cylinder from ``start`` to ``end`` (3,) (its axis is the primitive's z)."""
    start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    rotation = np.column_stack([x, np.cross(z, x), z])
    return fg.CylinderPrimitive(
        pose=pose(0.5 * (start + end), rotation),
        size=fg.Vector3(x=diameter_m, y=diameter_m, z=max(length, 1e-3)),
        color=color,
    )


def line_strip(points: list[fg.Point3], color: fg.Color, thickness_px: float = 3.0) -> fg.LinePrimitive:
    return fg.LinePrimitive(
        type=fg.LinePrimitiveLineType.LineStrip,
        pose=pose(np.zeros(3)),
        thickness=thickness_px,
        scale_invariant=True,
        points=points,
        color=color,
    )


def transform(stamp_ns: int, parent: str, child: str, placement: pin.SE3) -> fg.FrameTransform:
    """The parent-from-child ``placement`` as a Foxglove transform."""
    return fg.FrameTransform(
        timestamp=timestamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=vector3(placement.translation),
        rotation=quaternion(placement.rotation),
    )


def color(r: float, g: float, b: float, a: float = 1.0) -> fg.Color:
    return fg.Color(r=r, g=g, b=b, a=a)


# Colours as in the figures: fused paths by repetition, the model dashed grey there.
REPETITION_COLORS = (
    (0.12, 0.47, 0.71),
    (1.0, 0.50, 0.05),
    (0.17, 0.63, 0.17),
    (0.84, 0.15, 0.16),
    (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29),
)
MODEL_COLOR = color(0.5, 0.5, 0.5)
TRUTH_COLOR = color(0.0, 0.0, 0.0, 0.6)
P_COLOR = color(0.12, 0.47, 0.71, 0.45)
Q_COLOR = color(0.6, 0.6, 0.6, 0.25)
SIGMA_COLOR = color(0.84, 0.15, 0.16, 0.35)
OCCLUDER_COLOR = color(0.9, 0.6, 0.1, 0.6)
LINK_COLOR = color(0.7, 0.72, 0.75, 1.0)


def repetition_color(repetition: int, alpha: float = 1.0) -> fg.Color:
    r, g, b = REPETITION_COLORS[(repetition - 1) % len(REPETITION_COLORS)]
    return color(r, g, b, alpha)


def entity(
    stamp_ns: int,
    entity_id: str,
    frame_id: str = BASE_FRAME,
    lifetime_s: float = 0.0,
    frame_locked: bool = False,
    **primitives: Any,
) -> fg.SceneEntity:
    """A scene entity (``lifetime_s`` 0: until replaced).

    ``frame_locked``: it moves with its frame (the robot's links); otherwise
    it stays where its frame was at its timestamp (an observation's Sigma,
    an occluder seen from the camera at capture).
    """
    lifetime = fg.Duration(sec=int(lifetime_s), nsec=int(round((lifetime_s % 1.0) * 1e9)))
    return fg.SceneEntity(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        id=entity_id,
        lifetime=lifetime,
        frame_locked=frame_locked,
        **primitives,
    )


# -- the robot ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Link:
    """One link drawn as a cylinder from its joint to the next joint (or the flange), in its own frame."""

    frame: str
    parent: str
    end_in_frame: FloatArray


class RobotDrawing:
    """The arm's frames and primitives from the pinocchio model of :class:`UR5eKinematics`."""

    LINK_DIAMETER_M = 0.08

    def __init__(self, kinematics: UR5eKinematics | None = None) -> None:
        self._kinematics = kinematics or UR5eKinematics()
        model = self._kinematics.model
        joints = [model.names[j] for j in range(1, model.njoints)]
        flange = model.frames[model.getFrameId("flange")].placement
        links = []
        for index, name in enumerate(joints):
            after = model.jointPlacements[index + 2] if index + 2 < model.njoints else flange
            links.append(
                Link(name, BASE_FRAME if index == 0 else joints[index - 1], np.array(after.translation, dtype=float))
            )
        self.links: tuple[Link, ...] = tuple(links)

    def transforms(self, state: RobotState) -> fg.FrameTransforms:
        """base -> joint1 -> ... -> joint6 -> tool0 -> camera at the state's joint angles."""
        stamp = state.stamp_ns
        placements = self._kinematics.link_placements(state.joint_positions_rad)
        # strict=False: the six joints' links; the last placement (joint6 -> flange) is the next line's.
        out = [
            transform(stamp, link.parent, link.frame, placement)
            for link, placement in zip(self.links, placements, strict=False)
        ]
        out.append(transform(stamp, self.links[-1].frame, FLANGE_FRAME, placements[-1]))
        world_from_flange = pin.SE3.Identity()
        for placement in placements:
            world_from_flange = world_from_flange * placement
        world_from_camera = pin.SE3(
            quat_wxyz_to_matrix(np.array(state.camera_quat_wxyz, dtype=float)),
            np.array(state.camera_position_m, dtype=float),
        )
        out.append(transform(stamp, FLANGE_FRAME, CAMERA_FRAME, world_from_flange.actInv(world_from_camera)))
        return fg.FrameTransforms(transforms=out)

    def primitives(self, stamp_ns: int) -> fg.SceneUpdate:
        entities = [
            entity(
                stamp_ns,
                f"link/{link.frame}",
                link.frame,
                frame_locked=True,
                cylinders=[cylinder_between(np.zeros(3), link.end_in_frame, self.LINK_DIAMETER_M, LINK_COLOR)],
            )
            for link in self.links
        ]
        return fg.SceneUpdate(entities=entities)


# -- the scene ----------------------------------------------------------------------------------------


class _Rate:
    """Whether a channel is due, on the data's clock (a stamp going backwards, e.g. a new replay, resets it)."""

    def __init__(self, hz: float) -> None:
        self._period_ns = int(1e9 / hz)
        self._next_ns: int | None = None

    def due(self, stamp_ns: int) -> bool:
        if self._next_ns is not None and self._next_ns - self._period_ns <= stamp_ns < self._next_ns:
            return False
        self._next_ns = stamp_ns + self._period_ns
        return True


@dataclass
class _RepetitionView:
    """What is drawn of one repetition so far (built once per point: a path is sent again, not rebuilt)."""

    skill: str
    repetition: int
    fused: list[fg.Point3] = field(default_factory=list)
    trail: list[fg.SpherePrimitive] = field(default_factory=list)
    next_trail_ns: int = 0


class Scene:
    """The Foxglove scene of one cell, built incrementally from its messages (see the module docstring).

    Not thread-safe: one caller feeds it (the viz service's worker, the exporter's loop).
    """

    TRUTH_WINDOW = 400

    def __init__(self, settings: SceneSettings | None = None, kinematics: UR5eKinematics | None = None) -> None:
        self.settings = settings or SceneSettings()
        self._robot = RobotDrawing(kinematics)
        s = self.settings
        self._rates = {
            topics.TRANSFORMS: _Rate(s.transforms_hz),
            topics.PATHS: _Rate(s.paths_hz),
            topics.ELLIPSOIDS: _Rate(s.ellipsoids_hz),
            topics.OCCLUDER: _Rate(s.occluder_hz),
            topics.IMAGE: _Rate(s.image_hz),
            topics.CALIBRATION: _Rate(1.0 / s.calibration_period_s),
            topics.ROBOT: _Rate(1.0 / s.robot_period_s),
        }
        self._repetitions: dict[int, _RepetitionView] = {}
        self._models: dict[tuple[str, int], list[fg.Point3]] = {}
        self._truth: deque[GroundTruthPoint] = deque(maxlen=self.TRUTH_WINDOW)
        self._truth_arrays: tuple[FloatArray, FloatArray] | None = None
        self._truth_paths: dict[int, list[fg.Point3]] = {}
        self._sigma: tuple[int, FloatArray, FloatArray] | None = None
        self._image_width: int | None = None
        self._handlers: dict[type[Message], Callable[[Any], list[VizMessage]]] = {
            RobotState: self.on_robot_state,
            FusionEstimate: self.on_estimate,
            FingertipObservation: self.on_observation,
            GroundTruthPoint: self.on_ground_truth,
            RepetitionEvent: self.on_event,
            ModelRecord: self.on_model,
            CompressedImage: self.on_preview,
        }

    # -- dispatch ----------------------------------------------------------------------------------

    def on_message(self, message: Message) -> list[VizMessage]:
        """The Foxglove messages one pipeline message produces (often none: rate limits, unused types)."""
        handler = self._handlers.get(type(message))
        return [] if handler is None else handler(message)

    def draws(self, model: type[Message] | None) -> bool:
        """Whether messages of ``model`` can produce anything (others need not even be decoded)."""
        return model in self._handlers

    def _due(self, topic: VizTopic, stamp_ns: int) -> bool:
        return self._rates[topic].due(stamp_ns)

    @staticmethod
    def _out(topic: VizTopic, message: Any, stamp_ns: int) -> VizMessage:
        return VizMessage(topic, message.encode(), stamp_ns)

    # -- per message type --------------------------------------------------------------------------

    def on_robot_state(self, state: RobotState) -> list[VizMessage]:
        out = []
        if self._due(topics.ROBOT, state.stamp_ns):
            out.append(self._out(topics.ROBOT, self._robot.primitives(state.stamp_ns), state.stamp_ns))
        if self._due(topics.TRANSFORMS, state.stamp_ns):
            out.append(self._out(topics.TRANSFORMS, self._robot.transforms(state), state.stamp_ns))
        return out

    def on_observation(self, observation: FingertipObservation) -> list[VizMessage]:
        stamp = observation.stamp_ns
        out = []
        if self._due(topics.CALIBRATION, stamp):
            out.append(self._out(topics.CALIBRATION, camera_calibration(observation, self._image_width), stamp))
        if observation.point_camera_m is not None:
            p = np.array(observation.point_camera_m, dtype=float)
            sigma = camera_covariance(p, observation.intrinsics, self.settings.camera_model, observation.occluded)
            self._sigma = (stamp, p, sigma)
        boxes = [b for b in observation.occluder_boxes if b.depth_m is not None]
        if boxes and self._due(topics.OCCLUDER, stamp):
            spheres = [occluder_primitive(box, observation) for box in boxes]
            out.append(
                self._out(
                    topics.OCCLUDER,
                    fg.SceneUpdate(
                        entities=[entity(stamp, "occluders", CAMERA_FRAME, lifetime_s=1.0, spheres=spheres)]
                    ),
                    stamp,
                )
            )
        return out

    def on_ground_truth(self, truth: GroundTruthPoint) -> list[VizMessage]:
        self._truth.append(truth)
        self._truth_arrays = None
        self._truth_paths.setdefault(truth.repetition, []).append(point(truth.position_m))
        return []

    def on_model(self, record: ModelRecord) -> list[VizMessage]:
        """A trained model: its path (the DMP rolled out, as the next repetition's x1) becomes the model path."""
        # Only x1 is drawn: the rollout on the record's own ticks, whatever rule builds Q.
        x1 = prior_from_record(record, ModelSettings(tick_s=record.covariance_dt_s, rule="paper")).x1
        if x1 is not None:
            self._models[(record.skill, record.repetition + 1)] = [point(p) for p in x1[:: max(1, len(x1) // 500)]]
        return []

    @property
    def models(self) -> list[str]:
        """The model paths known, as ``skill/repetition`` (the repetition they are the model of)."""
        return [f"{skill}/{repetition}" for skill, repetition in sorted(list(self._models))]

    def on_preview(self, image: CompressedImage) -> list[VizMessage]:
        if not self._due(topics.IMAGE, image.stamp_ns):
            return []
        data = base64.b64decode(image.data)
        self._image_width = image_width(data, image.format) or self._image_width
        return [
            self._out(
                topics.IMAGE,
                fg.CompressedImage(
                    timestamp=timestamp(image.stamp_ns), frame_id=CAMERA_FRAME, data=data, format=image.format
                ),
                image.stamp_ns,
            )
        ]

    def on_event(self, event: RepetitionEvent) -> list[VizMessage]:
        stamp = event.stamp_ns
        if event.event == "started":
            self._repetitions[event.repetition] = _RepetitionView(event.skill, event.repetition)
        text = f"{event.skill} repetition {event.repetition} {event.event}"
        if event.reason:
            text += f": {event.reason}"
        if event.progress is not None and event.progress.size_improvement is not None:
            text += (
                f" (uncertainty size down {100 * event.progress.size_improvement:.0f} %"
                f"{'; enough repetitions' if event.progress.enough else ''})"
            )
        level = fg.LogLevel.Warning if event.event in ("aborted", "store_failed") else fg.LogLevel.Info
        return [
            self._out(
                topics.EVENTS,
                fg.Log(timestamp=timestamp(stamp), level=level, message=text, name="fusion", file="", line=0),
                stamp,
            )
        ]

    def on_estimate(self, estimate: FusionEstimate) -> list[VizMessage]:
        stamp = estimate.stamp_ns
        view = self._repetitions.get(estimate.repetition)
        if view is None or view.skill != estimate.skill:
            view = self._repetitions[estimate.repetition] = _RepetitionView(estimate.skill, estimate.repetition)
        p = np.array(estimate.position_m, dtype=float)
        P = np.array(estimate.covariance_m2, dtype=float)
        Q = np.array(estimate.model_covariance_m2, dtype=float)
        view.fused.append(point(p))
        if stamp >= view.next_trail_ns:
            view.trail.append(ellipsoid(p, P, repetition_color(view.repetition, 0.3), self.settings))
            view.next_trail_ns = stamp + int(self.settings.trail_period_s * 1e9)
        out = [VizMessage(topics.METRICS, self.metrics(estimate, p, P, Q).model_dump_json().encode(), stamp)]
        if self._due(topics.ELLIPSOIDS, stamp):
            out.append(self._out(topics.ELLIPSOIDS, self._ellipsoids(estimate, view, p, P, Q), stamp))
        if self._due(topics.PATHS, stamp):
            out.append(self._out(topics.PATHS, self._paths(estimate, view), stamp))
        return out

    # -- builders ----------------------------------------------------------------------------------

    def metrics(self, estimate: FusionEstimate, p: FloatArray, P: FloatArray, Q: FloatArray) -> VizMetrics:
        sign_p, log_det_p = np.linalg.slogdet(P)
        _, log_det_q = np.linalg.slogdet(Q)
        error = nees = None
        truth = self._truth_at(estimate.stamp_ns)
        if truth is not None and sign_p > 0:
            difference = p - truth
            error = float(np.linalg.norm(difference))
            nees = float(difference @ np.linalg.solve(P, difference))
        return VizMetrics(
            timestamp={"sec": estimate.stamp_ns // 1_000_000_000, "nsec": estimate.stamp_ns % 1_000_000_000},
            skill=estimate.skill,
            repetition=estimate.repetition,
            tick=estimate.tick,
            t_s=estimate.t_s,
            det_p_m6=float(sign_p * np.exp(log_det_p)),
            log_det_p=float(log_det_p),
            log_det_q=float(log_det_q),
            measurements=estimate.measurements,
            phase_s=estimate.phase_s,
            error_m=error,
            nees=nees,
        )

    def _truth_at(self, stamp_ns: int) -> FloatArray | None:
        """The ground truth interpolated at a stamp, None without truth around it (within 50 ms)."""
        if not self._truth:
            return None
        if self._truth_arrays is None:  # rebuilt only when a truth point arrived since
            order = sorted(self._truth, key=lambda t: t.stamp_ns)
            self._truth_arrays = (
                np.array([t.stamp_ns for t in order], dtype=float),
                np.array([t.position_m for t in order]),
            )
        stamps, positions = self._truth_arrays
        if not stamps[0] - 5e7 <= stamp_ns <= stamps[-1] + 5e7:
            return None
        return np.array([np.interp(stamp_ns, stamps, positions[:, k]) for k in range(3)])

    def _ellipsoids(
        self, estimate: FusionEstimate, view: _RepetitionView, p: FloatArray, P: FloatArray, Q: FloatArray
    ) -> fg.SceneUpdate:
        s, stamp = self.settings, estimate.stamp_ns
        entities = [
            entity(stamp, "P", spheres=[ellipsoid(p, P, P_COLOR, s)]),
            entity(stamp, "Q", spheres=[ellipsoid(np.array(estimate.prediction_m), Q, Q_COLOR, s)]),
            entity(stamp, f"trail/{view.repetition}", spheres=view.trail),
        ]
        if self._sigma is not None and stamp - self._sigma[0] < 200_000_000:
            _, point_camera, sigma = self._sigma
            entities.append(
                entity(
                    stamp,
                    "Sigma",
                    CAMERA_FRAME,
                    lifetime_s=0.5,
                    spheres=[ellipsoid(point_camera, sigma, SIGMA_COLOR, s)],
                )
            )
        else:
            entities.append(entity(stamp, "Sigma", CAMERA_FRAME, lifetime_s=1e-3))
        return fg.SceneUpdate(entities=entities)

    def _paths(self, estimate: FusionEstimate, view: _RepetitionView) -> fg.SceneUpdate:
        stamp = estimate.stamp_ns
        entities = [
            entity(stamp, f"fused/{view.repetition}", lines=[line_strip(view.fused, repetition_color(view.repetition))])
        ]
        model = self._models.get((view.skill, view.repetition))
        if model is not None:
            entities.append(entity(stamp, "model", lines=[line_strip(model, MODEL_COLOR, 2.0)]))
        truth = self._truth_paths.get(view.repetition)
        if truth:
            entities.append(entity(stamp, f"truth/{view.repetition}", lines=[line_strip(truth, TRUTH_COLOR, 1.5)]))
        return fg.SceneUpdate(entities=entities)


def camera_calibration(observation: FingertipObservation, image_width_px: int | None = None) -> fg.CameraCalibration:
    """The observation's intrinsics as a frustum (its pixels are undistorted: no distortion).

    ``image_width_px``: the width of the images shown with it (the preview is
    scaled down); the calibration is scaled to match, as Foxglove's image
    panel expects.
    """
    k = observation.intrinsics
    scale = 1.0 if image_width_px is None else image_width_px / k.width_px
    fx, fy, cx, cy = k.fx_px * scale, k.fy_px * scale, k.cx_px * scale, k.cy_px * scale
    return fg.CameraCalibration(
        timestamp=timestamp(observation.stamp_ns),
        frame_id=CAMERA_FRAME,
        width=round(k.width_px * scale),
        height=round(k.height_px * scale),
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


def image_width(data: bytes, image_format: str) -> int | None:
    """The width of a PNG or JPEG image from its header (None if the header is not understood)."""
    if image_format == "png":
        return int.from_bytes(data[16:20], "big") if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 else None
    offset = 2
    while offset + 9 <= len(data) and data[offset] == 0xFF:
        marker, length = data[offset + 1], int.from_bytes(data[offset + 2 : offset + 4], "big")
        # Start-of-frame markers carry the size (C4, C8 and CC are other segments).
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[offset + 7 : offset + 9], "big")
        offset += 2 + length
    return None


def occluder_sphere(box: OccluderBox, intrinsics: CameraIntrinsics) -> tuple[FloatArray, float]:
    """The sphere a detector box and its depth describe: centre (3,) in the camera frame and radius.

    The inverse of the silhouette of a sphere (``laif.common.scene.sphere_box``):
    the ray through the box centre meets the surface at the box's depth
    (along the optical axis), at distance ``L`` along the ray; the box's half
    width ``h`` is ``fx r / sqrt(D^2 - r^2)`` for a centre at distance ``D = L + r``,
    so ``sin(alpha) = r / D`` with ``tan(alpha) = h / fx``, and ``r = L s / (1 - s)``.
    """
    u, v = 0.5 * (box.x_min_px + box.x_max_px), 0.5 * (box.y_min_px + box.y_max_px)
    ray = viewing_ray(np.array([u, v]), intrinsics)
    near = float(box.depth_m) / ray[2]
    tangent = 0.5 * (box.x_max_px - box.x_min_px) / intrinsics.fx_px
    sine = tangent / np.sqrt(1.0 + tangent**2)
    radius = near * sine / (1.0 - sine)
    return ray * (near + radius), float(radius)


def occluder_primitive(box: OccluderBox, observation: FingertipObservation) -> fg.SpherePrimitive:
    centre, radius = occluder_sphere(box, observation.intrinsics)
    return fg.SpherePrimitive(
        pose=pose(centre), size=fg.Vector3(x=2 * radius, y=2 * radius, z=2 * radius), color=OCCLUDER_COLOR
    )
