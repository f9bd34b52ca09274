"""The UR5e's factory kinematic calibration: read from the controller, kept in a file, used by the kinematics.

Universal Robots measures every arm at the factory and stores a DH correction
per joint in the controller (``delta_theta``, ``delta_a``, ``delta_d``,
``delta_alpha`` in its ``calibration.conf``). The controller's primary
interface (TCP port 30001; 30011 is its read-only twin, which an e-series also
serves in local mode) sends the corrected table, nominal plus delta, in the
KinematicsInfo sub-package of its Robot State message.

Wire format (big-endian, as the primary interface documents it and
Universal Robots' client library parses it):

- a message: ``int32`` length of the whole message (this header included),
  ``uint8`` type, body. Type 16 is a Robot State message; others (version,
  text, error code...) are skipped.
- a Robot State body: sub-packages one after another, each ``uint32`` length
  (its header included), ``uint8`` sub-type, payload. Sub-type 5 is
  KinematicsInfo.
- a KinematicsInfo payload: ``uint32 checksum[6]``, ``double theta[6]``,
  ``double a[6]``, ``double d[6]``, ``double alpha[6]``, then the calibration
  status (``uint32``, which the documentation gives as one byte: both are
  read; 2 means linearised, i.e. the factory calibration is in force; 0 not
  initialised, 1 not linearised).

:func:`read_kinematics_info` connects, reads until a KinematicsInfo arrives
(or the timeout), and sends nothing. :class:`KinematicCalibration` is the file
(TOML) the robot bridge's ``[kinematics] calibration_file`` names: the deltas
against the nominal UR5e table and where and when they were read.
``laif robot-bridge calibration --host ROBOT -o FILE`` does both.

A real calibration's deltas are not all small: the shoulder, elbow and wrist-1
axes are nominally parallel, so their DH ``d`` and ``theta`` deltas are metres
to hundreds of metres and radians that cancel (a tilt of a milliradian moves
the common normal far along the axes). What the calibration changes is the
pose: :func:`correction_size` measures it against the nominal model, and a
file whose correction exceeds :data:`MAX_PLAUSIBLE_CORRECTION_M` (the
calibration of another model, e.g. a UR10e's deltas on a UR5e, moves the
flange by ~0.1 m) is refused.
"""

from __future__ import annotations

import hashlib
import math
import os
import socket
import struct
import time
import tomllib
from collections import Counter
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal, NamedTuple, Self

import numpy as np
import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from laif.common.errors import LaifError
from laif.common.geometry import so3_log
from laif.common.messages import Joints6
from laif.services.robot_bridge.kinematics import N_JOINTS, NOMINAL_DH, DHParameters, UR5eKinematics

#: The controller's primary interface, and its read-only twin (served in local mode too).
PRIMARY_PORT = 30001
PRIMARY_READ_ONLY_PORT = 30011
#: Message type of a Robot State message, and sub-package type of KinematicsInfo in it.
ROBOT_STATE_MESSAGE = 16
KINEMATICS_INFO_PACKAGE = 5
#: Calibration status of a controller whose factory calibration is in force.
CALIBRATION_LINEARISED = 2
CALIBRATION_STATUS_NAMES = {0: "not initialised", 1: "not linearised", 2: "linearised"}

MESSAGE_HEADER = struct.Struct(">iB")
SUB_PACKAGE_HEADER = struct.Struct(">IB")
#: checksum[6] (uint32), then theta, a, d, alpha (6 doubles each).
KINEMATICS_INFO = struct.Struct(">6I24d")
#: A primary-interface message is a few kB; a longer length field means this is not one.
MAX_MESSAGE_BYTES = 1 << 20
#: Calibrated against nominal flange pose beyond this, m: not a calibration of this arm's model.
MAX_PLAUSIBLE_CORRECTION_M = 0.02
#: Configurations :func:`correction_size` samples (seeded, so the figures repeat).
CORRECTION_SAMPLES = 2000


class CalibrationError(LaifError):
    """The calibration could not be read, parsed or loaded (the message says what and where)."""


class KinematicsInfo(NamedTuple):
    """A KinematicsInfo sub-package: the controller's corrected DH table."""

    checksums: tuple[int, ...]
    dh: DHParameters
    calibration_status: int | None


class PrimaryStream:
    """Splits the primary interface's byte stream into messages, however it arrives in pieces.

    :attr:`seen` counts the types of the messages split so far (for an error
    that says what did arrive).
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.seen: Counter[int] = Counter()

    def feed(self, data: bytes) -> Iterator[tuple[int, bytes]]:
        """Append ``data``; yield each complete message as ``(type, body)``.

        Raises
        ------
        CalibrationError
            On a length field that no primary-interface message has.
        """
        self._buffer += data
        while len(self._buffer) >= MESSAGE_HEADER.size:
            length, kind = MESSAGE_HEADER.unpack_from(self._buffer)
            if not MESSAGE_HEADER.size <= length <= MAX_MESSAGE_BYTES:
                raise CalibrationError(f"not a UR primary interface: a message of length {length}")
            if len(self._buffer) < length:
                return
            body = bytes(self._buffer[MESSAGE_HEADER.size : length])
            del self._buffer[:length]
            self.seen[kind] += 1
            yield kind, body


def robot_state_packages(body: bytes) -> Iterator[tuple[int, bytes]]:
    """The sub-packages ``(type, payload)`` of a Robot State message's body."""
    offset = 0
    while offset < len(body):
        if len(body) - offset < SUB_PACKAGE_HEADER.size:
            raise CalibrationError(f"robot state message: {len(body) - offset} stray bytes at its end")
        length, kind = SUB_PACKAGE_HEADER.unpack_from(body, offset)
        if length < SUB_PACKAGE_HEADER.size or offset + length > len(body):
            raise CalibrationError(
                f"robot state message: sub-package of type {kind} with length {length} at byte {offset} of {len(body)}"
            )
        yield kind, body[offset + SUB_PACKAGE_HEADER.size : offset + length]
        offset += length


def parse_kinematics_info(payload: bytes) -> KinematicsInfo:
    """A KinematicsInfo payload (the sub-package without its 5-byte header)."""
    if len(payload) < KINEMATICS_INFO.size:
        raise CalibrationError(f"KinematicsInfo of {len(payload)} bytes; it has at least {KINEMATICS_INFO.size}")
    values = KINEMATICS_INFO.unpack_from(payload)
    checksums, numbers = values[:N_JOINTS], values[N_JOINTS:]
    if not all(math.isfinite(v) for v in numbers):
        raise CalibrationError("KinematicsInfo holds a non-finite DH value")
    theta, a, d, alpha = (tuple(numbers[i * N_JOINTS : (i + 1) * N_JOINTS]) for i in range(4))
    rest = payload[KINEMATICS_INFO.size :]
    status = int.from_bytes(rest[:4], "big") if len(rest) >= 4 else (rest[0] if rest else None)
    return KinematicsInfo(tuple(checksums), DHParameters(theta=theta, d=d, a=a, alpha=alpha), status)


def kinematics_info_in(messages: Iterator[tuple[int, bytes]]) -> KinematicsInfo | None:
    """The first KinematicsInfo in a sequence of ``(type, body)`` messages, or ``None``."""
    for kind, body in messages:
        if kind != ROBOT_STATE_MESSAGE:
            continue
        for package, payload in robot_state_packages(body):
            if package == KINEMATICS_INFO_PACKAGE:
                return parse_kinematics_info(payload)
    return None


def read_kinematics_info(host: str, port: int = PRIMARY_PORT, timeout_s: float = 5.0) -> KinematicsInfo:
    """Connect to the controller's primary interface and return its KinematicsInfo; sends nothing.

    Raises
    ------
    CalibrationError
        When the connection fails or closes, or no KinematicsInfo arrives within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    where = f"{host}:{port}"
    stream = PrimaryStream()
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as connection:
            while (remaining := deadline - time.monotonic()) > 0.0:
                connection.settimeout(remaining)
                try:
                    data = connection.recv(65536)
                except TimeoutError:
                    break
                if not data:
                    raise CalibrationError(
                        f"{where} closed the connection before sending its KinematicsInfo (an e-series in local "
                        f"mode drops port {PRIMARY_PORT}: use its read-only twin, --port {PRIMARY_READ_ONLY_PORT}, "
                        "or switch the pendant to remote control)"
                    )
                info = kinematics_info_in(stream.feed(data))
                if info is not None:
                    return info
    except OSError as exc:
        raise CalibrationError(f"cannot read the primary interface at {where}: {exc}") from exc
    seen = ", ".join(f"{count} of type {kind}" for kind, count in sorted(stream.seen.items())) or "none"
    raise CalibrationError(
        f"no KinematicsInfo from {where} within {timeout_s} s (messages received: {seen}); "
        "is this a UR controller's primary interface?"
    )


class CorrectionSize(NamedTuple):
    """How far a calibrated model's flange is from the nominal model's, over random configurations."""

    position_median_mm: float
    position_p95_mm: float
    position_max_mm: float
    rotation_median_mrad: float
    rotation_max_mrad: float
    configurations: int

    def summary(self) -> str:
        return (
            f"the flange moves by {self.position_median_mm:.2f} mm median, {self.position_p95_mm:.2f} mm p95, "
            f"{self.position_max_mm:.2f} mm max and turns by {self.rotation_median_mrad:.2f} mrad median, "
            f"{self.rotation_max_mrad:.2f} mrad max ({self.configurations} random configurations)"
        )


def correction_size(dh: DHParameters, samples: int = CORRECTION_SAMPLES, seed: int = 0) -> CorrectionSize:
    """The flange pose of the model with ``dh`` against the nominal UR5e, at ``samples`` seeded configurations."""
    calibrated, nominal = UR5eKinematics(dh=dh), UR5eKinematics()
    configurations = np.random.default_rng(seed).uniform(-np.pi, np.pi, size=(samples, N_JOINTS))
    positions, rotations = np.empty(samples), np.empty(samples)
    for i, q in enumerate(configurations):
        p_cal, r_cal = calibrated.flange_pose(q)
        p_nom, r_nom = nominal.flange_pose(q)
        positions[i] = np.linalg.norm(p_cal - p_nom)
        rotations[i] = np.linalg.norm(so3_log(r_nom.T @ r_cal))
    return CorrectionSize(
        float(np.median(positions)) * 1e3,
        float(np.percentile(positions, 95)) * 1e3,
        float(positions.max()) * 1e3,
        float(np.median(rotations)) * 1e3,
        float(rotations.max()) * 1e3,
        samples,
    )


def _delta(values: tuple[float, ...], nominal: tuple[float, ...]) -> Joints6:
    return tuple(float(v) - n for v, n in zip(values, nominal, strict=True))  # type: ignore[return-value]


class KinematicCalibration(BaseModel):
    """A UR5e's factory calibration: the controller's DH deltas against the nominal table, and their origin.

    Loading checks that it is a UR5e's (the correction stays below
    :data:`MAX_PLAUSIBLE_CORRECTION_M` at a set of configurations).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    robot: Literal["UR5e"] = "UR5e"
    source: str = Field(default="", description="Where it was read (host:port).")
    read_at: str = Field(default="", description="When it was read (ISO 8601, UTC).")
    calibration_status: int | None = Field(default=None, description="2: linearised (the factory calibration).")
    joint_checksums: tuple[int, int, int, int, int, int] | None = Field(
        default=None, description="The controller's per-joint checksums (which joints were calibrated)."
    )
    delta_theta_rad: Joints6 = (0.0,) * 6
    delta_a_m: Joints6 = (0.0,) * 6
    delta_d_m: Joints6 = (0.0,) * 6
    delta_alpha_rad: Joints6 = (0.0,) * 6

    @model_validator(mode="after")
    def _a_ur5e_calibration(self) -> Self:
        kinematics, nominal = UR5eKinematics(dh=self.dh()), UR5eKinematics()
        for q in np.random.default_rng(1).uniform(-np.pi, np.pi, size=(50, N_JOINTS)):
            moved = float(np.linalg.norm(kinematics.flange_pose(q)[0] - nominal.flange_pose(q)[0]))
            if moved > MAX_PLAUSIBLE_CORRECTION_M:
                raise ValueError(
                    f"these deltas move the flange of a UR5e by {moved * 1e3:.0f} mm at q = "
                    f"{np.round(q, 3).tolist()}: not a UR5e's calibration (another model's?); a "
                    f"factory calibration corrects a few mm (limit {MAX_PLAUSIBLE_CORRECTION_M} m)"
                )
        return self

    @classmethod
    def from_kinematics_info(cls, info: KinematicsInfo, source: str = "", read_at: str | None = None) -> Self:
        """The deltas of a KinematicsInfo against the nominal UR5e table."""
        dh = info.dh
        return cls(
            source=source,
            read_at=read_at if read_at is not None else datetime.now(UTC).isoformat(timespec="seconds"),
            calibration_status=info.calibration_status,
            joint_checksums=info.checksums,
            delta_theta_rad=_delta(dh.theta, NOMINAL_DH.theta),
            delta_a_m=_delta(dh.a, NOMINAL_DH.a),
            delta_d_m=_delta(dh.d, NOMINAL_DH.d),
            delta_alpha_rad=_delta(dh.alpha, NOMINAL_DH.alpha),
        )

    def dh(self) -> DHParameters:
        """The calibrated table: nominal plus deltas."""
        return DHParameters(
            theta=tuple(n + v for n, v in zip(NOMINAL_DH.theta, self.delta_theta_rad, strict=True)),
            d=tuple(n + v for n, v in zip(NOMINAL_DH.d, self.delta_d_m, strict=True)),
            a=tuple(n + v for n, v in zip(NOMINAL_DH.a, self.delta_a_m, strict=True)),
            alpha=tuple(n + v for n, v in zip(NOMINAL_DH.alpha, self.delta_alpha_rad, strict=True)),
        )

    @property
    def identifier(self) -> str:
        """A short hash of the deltas: which calibration a model uses (in the bridge's status)."""
        numbers = self.delta_theta_rad + self.delta_a_m + self.delta_d_m + self.delta_alpha_rad
        return "calib_" + hashlib.sha256(repr(numbers).encode()).hexdigest()[:12]

    @property
    def linearised(self) -> bool:
        return self.calibration_status == CALIBRATION_LINEARISED

    def to_toml(self) -> str:
        header = (
            f"# The factory kinematic calibration of a UR5e ({self.identifier}), read by `laif robot-bridge "
            "calibration`:\n# the controller's DH deltas against the nominal UR5e table (m, rad). Use it in the "
            'robot bridge\'s settings:\n#   [kinematics]\n#   calibration_file = "<this file>"\n'
        )
        return header + tomli_w.dumps(self.model_dump(exclude_none=True))

    def save(self, path: Path) -> None:
        """Write the file atomically (a reader never sees half of it)."""
        partial = path.with_name(f".{path.name}.partial")
        partial.write_text(self.to_toml(), encoding="utf-8")
        os.replace(partial, path)

    @classmethod
    def load(cls, path: Path) -> Self:
        """Read a calibration file; :class:`CalibrationError` names the file and the problem."""
        try:
            values = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise CalibrationError(f"cannot read the calibration file {path}: {exc}") from exc
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            field = ".".join(str(part) for part in first["loc"]) or "file"
            raise CalibrationError(f"calibration file {path}: {field}: {first['msg']}") from None
