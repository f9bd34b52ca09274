"""Typed messages exchanged over Zenoh, validated on every decode.

Conventions, stated once and repeated in the field names:

- Units are SI: metres, seconds, radians; covariances in m^2.
- ``stamp_ns`` is the *capture* time of the data (nanoseconds since the UNIX
  epoch, the producing host's clock), never the send time.
- ``frame_id`` names the frame of the geometric fields. ``"base"`` is the
  world frame (the robot base, {0} in the paper). Camera frames are OpenCV
  optical frames: x right, y down, z forward.
- Quaternions are Hamilton ``(w, x, y, z)`` and named ``*_quat_wxyz``; a pose
  ``(position, quat)`` maps child coordinates to parent ones
  (``p_parent = R(quat) p_child + position``).
- Matrices are nested row-major lists.

Every message has a ``schema_version``; a payload with another version is
rejected rather than half-understood. Every message type also bounds its
encoded size (``MAX_PAYLOAD_BYTES``), which receivers check before decoding,
and commands parse their numbers strictly (``true`` or ``"0.05"`` is not a
number). :meth:`Message.decode` raises
:class:`~laif.common.errors.InvalidMessage` naming the field and value for
anything that is not a valid message: bytes that are not JSON, wrong fields,
NaN or infinite numbers, wrong shapes, covariances that are not symmetric
positive definite, quaternions that are not unit length.
"""

from __future__ import annotations

import base64
import math
from typing import Annotated, Any, ClassVar, Literal, Self

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from laif.common.errors import InvalidMessage
from laif.common.settings import ModelSettings

QUATERNION_NORM_TOLERANCE = 1e-3
SYMMETRY_TOLERANCE = 1e-9
#: Largest payload of a message type unless it says otherwise, bytes (an observation with 100 boxes is ~20 kB).
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024
#: Largest payload of a command (a twist or a robot command is a few hundred bytes), bytes.
COMMAND_MAX_PAYLOAD_BYTES = 1024
#: Largest payload of a model record (P(t) and the fit residual of a repetition of minutes), bytes.
MODEL_MAX_PAYLOAD_BYTES = 256 * 1024 * 1024
#: Largest camera twist a message may carry: the UR5e's rated tool speed, m/s, and its joint speed, rad/s.
MAX_TWIST_LINEAR_M_S = 1.0
MAX_TWIST_ANGULAR_RAD_S = math.pi
#: Smallest ``speed_scale`` of a robot move (a full-range move then takes minutes, not 1e300 s).
MIN_SPEED_SCALE = 0.01


def _unit_quaternion(q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    w, x, y, z = q  # the same sum as sum(c * c for c in q), without a generator (every robot state, 500 Hz)
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"quaternion norm {norm:.6g} is not 1 within {QUATERNION_NORM_TOLERANCE}")
    return q


def is_symmetric_positive_definite_3x3(rows: tuple[tuple[float, float, float], ...]) -> bool:
    """Symmetry and Cholesky test in plain Python: a 3x3 validates faster than through numpy."""
    (a, b, c), (d, e, f), (g, h, i) = rows
    tolerance = SYMMETRY_TOLERANCE * max(abs(a), abs(e), abs(i))
    if abs(b - d) > tolerance or abs(c - g) > tolerance or abs(f - h) > tolerance:
        return False
    if a <= 0.0:
        return False
    l21, l31 = b / a, c / a
    pivot2 = e - b * l21
    if pivot2 <= 0.0:
        return False
    pivot3 = i - c * l31 - (f - b * l31) ** 2 / pivot2
    return pivot3 > 0.0


def _spd(rows: tuple[tuple[float, float, float], ...]) -> tuple[tuple[float, float, float], ...]:
    if not is_symmetric_positive_definite_3x3(rows):
        raise ValueError("covariance is not symmetric positive definite")
    return rows


def is_symmetric_positive_semidefinite_3x3(rows: tuple[tuple[float, float, float], ...]) -> bool:
    """Symmetry, and every principal minor non-negative (within rounding of the largest entry): PSD."""
    (a, b, c), (d, e, f), (g, h, i) = rows
    scale = max(abs(a), abs(e), abs(i), abs(b), abs(c), abs(f))
    tolerance = SYMMETRY_TOLERANCE * scale
    if abs(b - d) > tolerance or abs(c - g) > tolerance or abs(f - h) > tolerance:
        return False
    minors_1 = (a, e, i)
    minors_2 = (a * e - b * b, a * i - c * c, e * i - f * f)
    determinant = a * (e * i - f * f) - b * (b * i - c * f) + c * (b * f - c * e)
    return (
        min(minors_1) >= -tolerance
        and min(minors_2) >= -tolerance * scale
        and determinant >= -tolerance * scale * scale
    )


def _psd(rows: tuple[tuple[float, float, float], ...]) -> tuple[tuple[float, float, float], ...]:
    if not is_symmetric_positive_semidefinite_3x3(rows):
        raise ValueError("information matrix is not symmetric positive semidefinite")
    return rows


Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
Joints6 = tuple[float, float, float, float, float, float]
QuatWxyz = Annotated[tuple[float, float, float, float], AfterValidator(_unit_quaternion)]
Covariance3 = Annotated[tuple[Vec3, Vec3, Vec3], AfterValidator(_spd)]
Information3 = Annotated[tuple[Vec3, Vec3, Vec3], AfterValidator(_psd)]
Name = Annotated[str, Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.\-]+$")]


class Message(BaseModel):
    """Base of every message: version, capture stamp, frame, strict decoding."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    SCHEMA_VERSION: ClassVar[int] = 1
    #: Receivers drop a larger payload before decoding it (a 10 MB JSON array would hold the GIL for 0.3 s).
    MAX_PAYLOAD_BYTES: ClassVar[int] = DEFAULT_MAX_PAYLOAD_BYTES

    schema_version: int = Field(default=1, description="Schema version of this message type.")
    stamp_ns: int = Field(ge=0, description="Capture time of the data, ns since the UNIX epoch.")
    frame_id: str = Field(default="", max_length=128, description="Frame of the geometric fields.")

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, version: int) -> int:
        if version != cls.SCHEMA_VERSION:
            raise ValueError(f"unsupported schema version {version}; this build reads {cls.SCHEMA_VERSION}")
        return version

    def encode(self) -> bytes:
        """JSON bytes of the message (the wire and MCAP format)."""
        return self.__pydantic_serializer__.to_json(self)

    @classmethod
    def decode(cls, payload: bytes | bytearray | memoryview | str) -> Self:
        """Validate ``payload`` into a message or raise :class:`InvalidMessage`."""
        try:
            return cls.model_validate_json(payload)
        except ValidationError as exc:
            raise invalid_message(cls.__name__, exc) from None

    @classmethod
    def from_fields(cls, **fields: Any) -> Self:
        """Construct with validation, raising :class:`InvalidMessage` instead of pydantic's error."""
        try:
            return cls(**fields)
        except ValidationError as exc:
            raise invalid_message(cls.__name__, exc) from None


def invalid_message(model: str, exc: ValidationError) -> InvalidMessage:
    """The first problem of a pydantic ``ValidationError`` as an :class:`InvalidMessage`."""
    first = exc.errors(include_url=False)[0]
    field = ".".join(str(part) for part in first["loc"])
    return InvalidMessage(model, field, first.get("input"), first["msg"])


class CameraIntrinsics(BaseModel):
    """Pinhole intrinsics (pixels) and Brown-Conrady distortion of the image the pixels refer to."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    fx_px: float = Field(gt=0)
    fy_px: float = Field(gt=0)
    cx_px: float
    cy_px: float
    width_px: int = Field(gt=0)
    height_px: int = Field(gt=0)
    distortion_k1_k2_p1_p2_k3: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


class CameraNoise(BaseModel):
    """The pixel and depth noise of a camera and its fingertip detector (1 sigma): what fusion assumes, what the
    phase filter weighs with, and what the simulated camera draws from (0: an exact camera).

    The defaults are the paper's conservative 40 px, 0.3 m; ``laif calibrate noise`` identifies a real camera's
    from a fingertip held still (:mod:`laif.common.noise`).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    sigma_u_px: float = Field(default=40.0, ge=0, description="Pixel noise std along u.")
    sigma_v_px: float = Field(default=40.0, ge=0, description="Pixel noise std along v.")
    sigma_depth_m: float = Field(default=0.3, ge=0, description="Depth noise std.")

    def is_positive(self) -> bool:
        """Whether every std is positive (a noise a measurement covariance can be built from)."""
        return self.sigma_u_px > 0 and self.sigma_v_px > 0 and self.sigma_depth_m > 0


class OccluderBox(BaseModel):
    """An object detected in the image that may hide the fingertip."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    x_min_px: float
    y_min_px: float
    x_max_px: float
    y_max_px: float
    class_name: str = Field(max_length=64)
    score: float = Field(ge=0.0, le=1.0)
    depth_m: float | None = Field(default=None, gt=0, description="Depth at the box centre; None if missing.")

    @field_validator("x_max_px")
    @classmethod
    def _ordered_x(cls, x_max: float, info: Any) -> float:
        if "x_min_px" in info.data and x_max < info.data["x_min_px"]:
            raise ValueError("x_max_px < x_min_px")
        return x_max

    @field_validator("y_max_px")
    @classmethod
    def _ordered_y(cls, y_max: float, info: Any) -> float:
        if "y_min_px" in info.data and y_max < info.data["y_min_px"]:
            raise ValueError("y_max_px < y_min_px")
        return y_max


class FingertipObservation(Message):
    """One camera frame's view of the index fingertip (MediaPipe landmark 8), camera frame.

    ``point_camera_m`` is the back-projected fingertip when the depth is
    valid; with a missing depth it is ``None`` and only the viewing ray
    ``ray_camera`` (unit vector) carries information.
    """

    camera: Name = "camera"
    seq: int = Field(ge=0)
    hand_detected: bool
    hand_score: float = Field(default=0.0, ge=0.0, le=1.0)
    handedness: Literal["left", "right"] | None = None
    pixel_uv_px: Vec2 | None = Field(default=None, description="Undistorted fingertip pixel (u right, v down).")
    depth_m: float | None = Field(default=None, gt=0, description="Depth along the optical axis; None if missing.")
    ray_camera: Vec3 | None = Field(default=None, description="Unit viewing ray through the pixel, camera frame.")
    point_camera_m: Vec3 | None = None
    occluded: bool = False
    occluder_boxes: list[OccluderBox] = Field(default_factory=list, max_length=100)
    occluder_age_s: float | None = Field(default=None, ge=0, description="Age of the boxes at capture time.")
    intrinsics: CameraIntrinsics
    noise: CameraNoise | None = Field(
        default=None,
        description="The camera's identified pixel and depth noise (`laif calibrate noise`), which "
        "fusion and the viewpoint use for this observation; None: not identified.",
    )

    @field_validator("noise")
    @classmethod
    def _positive_noise(cls, noise: CameraNoise | None) -> CameraNoise | None:
        if noise is not None and not noise.is_positive():
            raise ValueError(
                "an identified noise must be positive: a zero std would make the observation infinitely confident"
            )
        return noise

    @field_validator("ray_camera")
    @classmethod
    def _unit_ray(cls, ray: Vec3 | None) -> Vec3 | None:
        if ray is not None and abs(math.sqrt(sum(c * c for c in ray)) - 1.0) > QUATERNION_NORM_TOLERANCE:
            raise ValueError("ray_camera is not a unit vector")
        return ray


class GroundTruthPoint(Message):
    """The simulated fingertip's true position (evaluation only), world frame."""

    position_m: Vec3
    repetition: int = Field(ge=0)
    t_s: float = Field(ge=0, description="Time since the start of the human's motion.")
    reference_time_s: float | None = Field(
        default=None, description="The true phase: where in the reference stroke the fingertip is (s)."
    )


class RobotState(Message):
    """Joint state and eye-in-hand camera pose, sampled by the robot loop (frame ``base``)."""

    joint_positions_rad: Joints6
    joint_velocities_rad_s: Joints6
    camera_position_m: Vec3
    camera_quat_wxyz: QuatWxyz
    mode: Literal["idle", "running", "moving", "stopped", "fault"]
    protective_stop: bool = False
    read_only: bool = Field(
        default=False,
        description="The bridge is in read_only mode (a dry run): it reads the robot and never commands it.",
    )
    commanded_joint_velocities_rad_s: Joints6 | None = Field(
        default=None,
        description="The joint velocity the loop commanded this cycle (read_only: would have "
        "commanded); None when it commanded none (a joint move the robot runs itself, "
        "a safety stop).",
    )


def _norm_at_most(limit: float, unit: str) -> AfterValidator:
    def check(vector: Vec3) -> Vec3:
        norm = math.sqrt(sum(c * c for c in vector))
        if norm > limit:
            raise ValueError(f"norm {norm:.6g} {unit} exceeds {limit:.6g} {unit}")
        return vector

    return AfterValidator(check)


class CameraTwistCommand(Message):
    """Commanded camera twist in the world frame: linear velocity of the camera origin, angular velocity.

    ``stamp_ns`` is when the command was computed; ``source_stamp_ns`` is the
    capture stamp of the observation it was computed from (for latency). The
    norms are bounded by the UR5e's rated speeds; the robot loop's own limits
    are tighter.
    """

    model_config = ConfigDict(strict=True)
    MAX_PAYLOAD_BYTES: ClassVar[int] = COMMAND_MAX_PAYLOAD_BYTES

    linear_m_s: Annotated[Vec3, _norm_at_most(MAX_TWIST_LINEAR_M_S, "m/s")]
    angular_rad_s: Annotated[Vec3, _norm_at_most(MAX_TWIST_ANGULAR_RAD_S, "rad/s")]
    source_stamp_ns: int = Field(default=0, ge=0)
    sender: Name = "viewpoint"


class FusionEstimate(Message):
    """The fused fingertip estimate at one tick of a repetition (frame ``base``)."""

    skill: Name
    repetition: int = Field(ge=1)
    tick: int = Field(ge=0)
    t_s: float = Field(ge=0)
    position_m: Vec3 = Field(description="Fused estimate p* (eq. 2).")
    covariance_m2: Covariance3 = Field(description="Fused covariance P (eq. 3).")
    prediction_m: Vec3 = Field(description="Model prediction x1.")
    model_covariance_m2: Covariance3 = Field(description="Model covariance Q.")
    measurements: int = Field(ge=0, description="Number of observations fused at this tick.")
    phase_s: float | None = Field(
        default=None,
        description="Where in the model this tick is (reference seconds; the model's x1 and Q are "
        "taken there). None: on the clock, tick k against the model's tick k.",
    )
    phase_std_s: float | None = Field(default=None, ge=0, description="The phase estimate's standard deviation.")
    phase_rate: float | None = Field(default=None, ge=0, description="Model seconds per second at this tick.")


class RepetitionStats(BaseModel):
    """Summary of one repetition's fused covariance."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    ticks: int = Field(ge=0)
    measured_ticks: int = Field(ge=0)
    duration_s: float = Field(ge=0)
    mean_det_P: float = Field(
        ge=0,
        description="Mean over the ticks of det P, m^6: the volume of the fused "
        "estimate's uncertainty ellipsoid, squared, up to a constant.",
    )
    max_det_P: float = Field(ge=0)
    skill_uncertainty_m: float | None = Field(
        default=None,
        ge=0,
        description="The learned skill's (the mean motion's) uncertainty, the median over the "
        "phase of sqrt(tr M): it shrinks with every repetition. None: a record "
        "before version 3.",
    )
    person_spread_m: float | None = Field(
        default=None,
        ge=0,
        description="The person's own spread around it, sqrt(mean tr S): the RMS distance of a "
        "repetition from the mean; it does not shrink. None: not estimated.",
    )
    person_spread_dof: float | None = Field(
        default=None,
        ge=0,
        description="How many repetitions' worth of evidence the spread rests on (its "
        "relative standard error is about sqrt(2 / dof)).",
    )


class RepetitionProgress(BaseModel):
    """After a repetition: how much it improved on the previous one, and whether another is worth it
    (:mod:`laif.common.progress`)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    det_P_improvement: float | None = Field(
        description="1 - mean det P / the previous repetition's; None for the first."
    )
    size_improvement: float | None = Field(
        description="1 - (that ratio)^(1/6): how much the uncertainty ellipsoid's size shrank."
    )
    camera_travel_m: float = Field(ge=0)
    camera_rotation_rad: float = Field(ge=0)
    threshold: float = Field(ge=0, le=1, description="The size improvement below which another repetition adds little.")
    skill_uncertainty_m: float | None = Field(
        default=None, ge=0, description="The skill's uncertainty after it (RepetitionStats)."
    )
    person_spread_m: float | None = Field(default=None, ge=0, description="The person's spread (RepetitionStats).")
    enough: bool = Field(
        description="Another repetition would add little: the skill's uncertainty below "
        "enough_skill_to_spread times the person's spread, or, without the spread, "
        "size_improvement < threshold."
    )


class RepetitionEvent(Message):
    """A change in a repetition's lifecycle."""

    skill: Name
    repetition: int = Field(ge=1)
    event: Literal["started", "stopped", "aborted", "trained", "store_failed"]
    reason: str = Field(default="", max_length=512)
    stats: RepetitionStats | None = None
    progress: RepetitionProgress | None = Field(default=None, description="On 'trained': the enough-repetitions cue.")


class RepetitionCommand(Message):
    """Operator request to the fusion service."""

    model_config = ConfigDict(strict=True)
    MAX_PAYLOAD_BYTES: ClassVar[int] = COMMAND_MAX_PAYLOAD_BYTES

    action: Literal["start", "stop", "abort"]
    skill: Name = "default"


class RobotCommand(Message):
    """Operator request to the robot bridge. ``move_to`` without ``joint_positions_rad`` goes to the start pose."""

    model_config = ConfigDict(strict=True)
    MAX_PAYLOAD_BYTES: ClassVar[int] = COMMAND_MAX_PAYLOAD_BYTES

    action: Literal["move_to", "stop", "resume"]
    joint_positions_rad: Joints6 | None = None
    speed_scale: float = Field(default=1.0, ge=MIN_SPEED_SCALE, le=1.0)

    @field_validator("joint_positions_rad")
    @classmethod
    def _within_hardware_range(cls, q: Joints6 | None) -> Joints6 | None:
        if q is not None and any(abs(angle) > 2.0 * math.pi for angle in q):
            raise ValueError("joint position outside the UR5e range [-2 pi, 2 pi]")
        return q


class CommandReply(Message):
    """Reply to any command: whether it was accepted and why not."""

    ok: bool
    message: str = Field(default="", max_length=2048)
    repetition: int | None = Field(
        default=None, ge=1, description="The repetition an accepted start, stop or abort applies to."
    )


class ModelSummary(BaseModel):
    """One stored repetition in a skill's listing."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    skill: Name
    repetition: int = Field(ge=1)
    stats: RepetitionStats


class ModelIndex(Message):
    """Listing of the model store (every skill and its stored repetitions)."""

    MAX_PAYLOAD_BYTES: ClassVar[int] = 16 * 1024 * 1024

    entries: list[ModelSummary] = Field(default_factory=list)


class ModelRecord(Message):
    """One repetition's learned model: DMP record and the fused covariance P(t) (frame ``base``).

    Only these are kept per repetition, not the raw observations (the paper's
    memory argument). ``covariances_m2[k]`` is P at ``t = k * covariance_dt_s``.
    """

    MAX_PAYLOAD_BYTES: ClassVar[int] = MODEL_MAX_PAYLOAD_BYTES

    skill: Name
    repetition: int = Field(ge=1)
    dmp: dict[str, Any] = Field(description="Versioned DMP record (see laif.common.dmp).")
    covariance_dt_s: float = Field(gt=0)
    covariances_m2: list[Covariance3] = Field(min_length=1, max_length=1_000_000)
    fit_residual_m: list[Vec3] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="DMP fit residual per tick (rollout minus training data); rebuilds Q = P + Q_fit.",
    )
    stats: RepetitionStats
    phase_map_s: list[float] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="An aligned repetition: the reference time (s) at each of its own ticks (covariance_dt_s "
        "apart); covariances_m2 and fit_residual_m are then on the reference ticks, and the DMP's "
        "duration is the repetition's own. Empty: fused on the clock, tick k against tick k.",
    )

    model: ModelSettings | None = Field(
        default=None,
        description="How the next repetition's model covariance is built from this record (what "
        "fusion and the viewpoint use); None: a record before version 3 (the reader's).",
    )
    spread_dt_s: float | None = Field(
        default=None, gt=0, description="The step, in reference seconds, of the phase grid of the fields below."
    )
    person_spread_m2: list[Covariance3] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="The person's spread S around the mean motion at each phase of the grid (how much a "
        "repetition differs from the next; laif.common.spread).",
    )
    person_spread_dof: list[float] = Field(
        default_factory=list, max_length=1_000_000, description="The evidence S rests on at each phase of the grid."
    )
    skill_covariances_m2: list[Covariance3] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="The skill's (the mean motion's) posterior covariance M at each phase of the grid; the next "
        "repetition's prior is M + S (+ the fit residual's).",
    )
    observed_information_m2: list[Information3] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="This repetition's data-only information (the sum of its measurements' inverse covariances) "
        "at each phase of the grid; later repetitions estimate the spread from these.",
    )
    observed_information_vector: list[Vec3] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="The matching information vector (sum of L p) at each phase of the grid.",
    )
    observed_phase_s: list[float] = Field(
        default_factory=list,
        max_length=1_000_000,
        description="This repetition's observations with a depth (not occluded), each once: the reference time of "
        "each (its phase at capture); later repetitions sample the spread with them.",
    )
    observed_points_m: list[Vec3] = Field(default_factory=list, max_length=1_000_000, description="Their world points.")
    observed_covariances_m2: list[Covariance3] = Field(
        default_factory=list, max_length=1_000_000, description="Their measurement covariances."
    )

    @model_validator(mode="after")
    def _phase_map_non_decreasing(self) -> ModelRecord:
        if any(b < a for a, b in zip(self.phase_map_s, self.phase_map_s[1:], strict=False)):
            raise ValueError("phase_map_s must be non-decreasing")
        grid = {
            len(self.person_spread_m2),
            len(self.person_spread_dof),
            len(self.skill_covariances_m2),
            len(self.observed_information_m2),
            len(self.observed_information_vector),
        }
        if len(grid) != 1:
            raise ValueError("the spread's fields must all hold one value per phase of the grid")
        if grid != {0} and self.spread_dt_s is None:
            raise ValueError("the spread's fields need spread_dt_s, the step of their phase grid")
        if not len(self.observed_phase_s) == len(self.observed_points_m) == len(self.observed_covariances_m2):
            raise ValueError("observed_phase_s, observed_points_m and observed_covariances_m2 must be as long")
        return self

    @property
    def has_spread(self) -> bool:
        """Whether the record carries the person's spread (version 3 with ``person_spread = "estimated"``)."""
        return bool(self.person_spread_m2)


class ServiceStatus(Message):
    """What a service's status queryable answers."""

    MAX_PAYLOAD_BYTES: ClassVar[int] = 1024 * 1024

    service: Name
    version: str
    state: Literal["starting", "running", "stopping", "fault"]
    uptime_s: float = Field(ge=0)
    counters: dict[str, int] = Field(default_factory=dict)
    settings: dict[str, Any] = Field(default_factory=dict)
    details: dict[str, Any] = Field(default_factory=dict)


class FoxgloveTime(BaseModel):
    """A time as Foxglove writes it: whole seconds and nanoseconds since the UNIX epoch."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, lt=1_000_000_000)


class CompressedImage(Message):
    """A compressed image (e.g. the perception preview), shaped like Foxglove's ``foxglove.CompressedImage``.

    ``timestamp`` repeats ``stamp_ns`` (the capture time) in Foxglove's
    ``{sec, nsec}`` form so Foxglove's image panel reads the message as is;
    ``data`` is the base64 of the compressed bytes and ``format`` their codec.
    """

    MAX_PAYLOAD_BYTES: ClassVar[int] = 16_500_000

    camera: Name = "camera"
    timestamp: FoxgloveTime
    format: Literal["jpeg", "png"] = "jpeg"
    # contentEncoding: how Foxglove (and any JSON-schema reader) knows the string holds bytes, as in
    # Foxglove's own JSON schema of CompressedImage.
    data: str = Field(
        max_length=16_000_000,
        pattern=r"^[A-Za-z0-9+/]*={0,2}$",
        description="Base64 of the compressed image bytes.",
        json_schema_extra={"contentEncoding": "base64"},
    )

    @field_validator("timestamp")
    @classmethod
    def _timestamp_is_the_stamp(cls, timestamp: FoxgloveTime, info: Any) -> FoxgloveTime:
        stamp = info.data.get("stamp_ns")
        if stamp is not None and timestamp.sec * 1_000_000_000 + timestamp.nsec != stamp:
            raise ValueError(f"timestamp {timestamp.sec}.{timestamp.nsec:09d} differs from stamp_ns {stamp}")
        return timestamp

    @classmethod
    def from_bytes(
        cls,
        stamp_ns: int,
        data: bytes,
        image_format: Literal["jpeg", "png"] = "jpeg",
        frame_id: str = "",
        camera: str = "camera",
    ) -> CompressedImage:
        """The message of compressed ``data`` captured at ``stamp_ns``."""
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        return cls.from_fields(
            stamp_ns=stamp_ns,
            frame_id=frame_id,
            camera=camera,
            timestamp=FoxgloveTime(sec=sec, nsec=nsec),
            format=image_format,
            data=base64.b64encode(data).decode("ascii"),
        )


ALL_MESSAGES: tuple[type[Message], ...] = (
    FingertipObservation,
    GroundTruthPoint,
    RobotState,
    CameraTwistCommand,
    FusionEstimate,
    RepetitionEvent,
    RepetitionCommand,
    RobotCommand,
    CommandReply,
    ModelIndex,
    ModelRecord,
    ServiceStatus,
    CompressedImage,
)
