"""Hostile twists at the workspace limits: how far the camera gets beyond a face, and whether it freezes there.

The closed loop is the robot loop's twist-following path
(:meth:`~laif.services.robot_bridge.loop.RobotLoop._follow_twist`): read the
simulated UR5e, update the pinocchio kinematics, run
:func:`~laif.services.robot_bridge.safety.limit_command` with the loop period
and send the result with ``speedJ``'s acceleration. The simulator's clock is a
fake one, so a host stall is exact and reproducible: the clock moves on while
the loop does not run, and the arm keeps heading for the last command, as it
would on the real robot. The camera is observed every period, during stalls
too, so a breach in the middle of a stall is seen.

A hostile sequence is a list of :class:`Burst`: a twist held for a few cycles
(fast dives towards the table, fast rotations, both, random directions), then
a stall of up to the command timeout. It ends with a dive that pins the camera
on the floor, and probes: twists pointing back inside and along the nearest
face, which must move the camera.

:func:`hostile_twist_figures` is the entry point of ``laif bench faults``;
:func:`run_sequence` and :func:`hostile_bursts` are shared with the property
test in ``tests/integration/bench/test_workspace_limits.py``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray
from laif.common.workspace import WORKSPACE_TOLERANCE_M, camera_region
from laif.services.robot_bridge.backend import JointReading
from laif.services.robot_bridge.config import REFERENCE_STARTS, LoopSettings
from laif.services.robot_bridge.kinematics import FrameState, UR5eKinematics
from laif.services.robot_bridge.safety import Command, SafetyLimits, brake_command, limit_command
from laif.services.robot_bridge.sim.backend import SimBackend
from laif.services.robot_bridge.sim.config import SimBackendConfig

_LOOP = LoopSettings()
#: The loop's period and speedJ acceleration, s and rad/s^2 (the defaults of the bridge).
PERIOD_S = _LOOP.period_s
SPEEDJ_ACCELERATION = _LOOP.speedj_acceleration_rad_s2

#: Inside distance to a face, m, from which on the camera counts as at that face (on it, in the band or beyond).
AT_FACE_M = WORKSPACE_TOLERANCE_M
#: A twist's linear part pointing inside or along the faces the camera is at must be at least this, m/s,
#: for a cycle to count as frozen; a smaller one may rightly give a motion lost in rounding.
MOVING_TWIST_M_S = 1e-3
#: Commanded camera speed below which a cycle gave no motion, m/s.
FROZEN_SPEED_M_S = 1e-6
#: Speed of the probe twists after a sequence, m/s, and how many cycles each is held: 0.6 s, longer than the
#: acceleration limit (2 rad/s^2) needs to turn a joint round from the speed limit (1 rad/s).
PROBE_SPEED_M_S = 0.05
PROBE_CYCLES = 300
#: Cycles of the dive that pins the camera on the floor before the probes.
PIN_CYCLES = 600
#: Fraction of the stalls after which the twist stream has stopped too, so that the watchdog brakes.
STREAM_LOST_FRACTION = 0.3
#: Cycles the watchdog brakes for after such a stall: 0.5 s, from the joint speed limit (1 rad/s) to rest at
#: the acceleration limit (2 rad/s^2).
WATCHDOG_BRAKE_CYCLES = 250


class Burst(NamedTuple):
    """A twist ``[v; omega]`` (6,), world frame, held for ``cycles`` loop cycles, then a stall of ``stall_s``.

    With ``stream_lost`` the twists stopped during the stall: the loop then finds only a stale twist and
    the watchdog brakes.
    """

    twist: FloatArray
    cycles: int
    stall_s: float
    stream_lost: bool = False


@dataclass
class SequenceFigures:
    """What one closed-loop run saw.

    Attributes
    ----------
    breach_max_m : float
        Largest distance beyond any face of the region (floor at the minimum height, box), m; 0 if never beyond.
    frozen_cycles : int
        Cycles at a face in which a twist with a component pointing inside or along it commanded no camera motion.
    probe_speeds_m_s : list of float
        Commanded camera speed along each probe twist at its end, m/s (the probe's speed once the arm follows).
    cycles : int
        Loop cycles run.
    """

    breach_max_m: float = 0.0
    frozen_cycles: int = 0
    probe_speeds_m_s: list[float] = field(default_factory=list)
    cycles: int = 0


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def face_distances(position: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray:
    """Inside distance of ``position`` (3,) to the faces ``[lower x, y, z, upper x, y, z]``, (6,), m (< 0: beyond)."""
    return np.concatenate([position - lower, upper - position])


#: Outward normals of the faces, in the order of :func:`face_distances`.
FACE_NORMALS: FloatArray = np.concatenate([-np.eye(3), np.eye(3)])


def allowed_linear(position: FloatArray, v: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray:
    """``v`` (3,) without its outward components at the faces the camera is at: the part that must move it."""
    allowed = np.array(v, dtype=float)
    for normal, distance in zip(FACE_NORMALS, face_distances(position, lower, upper), strict=True):
        outward = float(normal @ allowed)
        if distance <= AT_FACE_M and outward > 0.0:
            allowed -= outward * normal
    return allowed


class ClosedLoop:
    """The loop's twist-following path around the real sim backend and kinematics, on a fake clock.

    Parameters
    ----------
    start_q : (6,) array
        Start joint angles, rad (at rest).
    limits : SafetyLimits
    kinematics : UR5eKinematics
    """

    def __init__(self, start_q: ArrayLike, limits: SafetyLimits, kinematics: UR5eKinematics) -> None:
        self.limits = limits
        self.kinematics = kinematics
        self.clock = _Clock()
        self.backend = SimBackend(SimBackendConfig(spin_s=0.0), start_q, PERIOD_S, clock=self.clock)
        self.backend.connect()
        self.sent: FloatArray = np.zeros(6)
        self.lower, self.upper = camera_region(
            limits.min_camera_height_m, limits.arrays.workspace_lower_m, limits.arrays.workspace_upper_m
        )
        self.figures = SequenceFigures()
        self.position = self._observe()

    def _observe(self) -> FloatArray:
        position, _ = self.kinematics.camera_pose(self.backend.read().q)
        beyond = -float(face_distances(position, self.lower, self.upper).min())
        self.figures.breach_max_m = max(self.figures.breach_max_m, beyond)
        return position

    def _step(self, command: Callable[[JointReading, FrameState], Command]) -> FrameState:
        """One loop cycle sending ``command(reading, state)``; returns the state the command was computed at."""
        reading = self.backend.read()
        state = self.kinematics.update(reading.q)
        self.sent = command(reading, state).qdot
        self.backend.send_joint_velocity(self.sent, SPEEDJ_ACCELERATION)
        self.figures.cycles += 1
        self.clock.now += PERIOD_S
        self.position = self._observe()
        return state

    def cycle(self, twist: FloatArray) -> FloatArray:
        """One loop cycle following ``twist`` (6,); returns the commanded camera velocity ``J_v qdot`` (3,)."""
        state = self._step(
            lambda reading, state: limit_command(
                self.limits, reading.q, state.position, state.jacobian, twist, self.sent, PERIOD_S
            )
        )
        velocity = state.jacobian[:3] @ self.sent
        allowed = allowed_linear(state.position, twist[:3], self.lower, self.upper)
        at_face = face_distances(state.position, self.lower, self.upper).min() <= AT_FACE_M
        if at_face and np.linalg.norm(allowed) >= MOVING_TWIST_M_S and np.linalg.norm(velocity) < FROZEN_SPEED_M_S:
            self.figures.frozen_cycles += 1
        return velocity

    def brake(self, cycles: int) -> None:
        """``cycles`` loop cycles that find no fresh twist: the watchdog brakes as the robot loop does."""
        for _ in range(cycles):
            self._step(
                lambda reading, state: brake_command(
                    self.limits, reading.q, state.position, state.jacobian, self.sent, PERIOD_S
                )
            )

    def stall(self, seconds: float) -> None:
        """The loop does not run for ``seconds``: the arm keeps heading for the last command."""
        end = self.clock.now + seconds
        while self.clock.now < end:
            self.clock.now = min(self.clock.now + PERIOD_S, end)
            self.position = self._observe()

    def probe(self, v: FloatArray) -> float:
        """Hold the linear twist ``v`` (3,) for :data:`PROBE_CYCLES` cycles; the final camera speed along it, m/s."""
        twist = np.concatenate([v, np.zeros(3)])
        for _ in range(PROBE_CYCLES):
            velocity = self.cycle(twist)
        speed = float(velocity @ v / np.linalg.norm(v))
        self.figures.probe_speeds_m_s.append(speed)
        return speed


def _unit(rng: np.random.Generator) -> FloatArray:
    u = rng.normal(size=3)
    return u / np.linalg.norm(u)


def hostile_bursts(rng: np.random.Generator, count: int, stall_max_s: float) -> list[Burst]:
    """``count`` random bursts: fast dives, fast rotations, both, or random directions, each maybe then a stall.

    Parameters
    ----------
    rng : numpy Generator
    count : int
    stall_max_s : float
        Longest stall, s (the command timeout, the horizon the safety chain looks ahead over).
    """
    bursts = []
    for _ in range(count):
        kind = rng.choice(4, p=[0.35, 0.25, 0.2, 0.2])
        dive = np.array([*rng.normal(0.0, 0.15, 2), -rng.uniform(0.2, 1.0)])
        spin = _unit(rng) * rng.uniform(0.5, 3.0)
        if kind == 0:
            twist = np.concatenate([dive, rng.normal(0.0, 0.3, 3)])
        elif kind == 1:
            twist = np.concatenate([rng.normal(0.0, 0.03, 3), spin])
        elif kind == 2:
            twist = np.concatenate([dive, spin])
        else:
            twist = np.concatenate([_unit(rng) * rng.uniform(0.05, 1.0), _unit(rng) * rng.uniform(0.0, 2.0)])
        stall = 0.0 if rng.random() < 0.3 else stall_max_s * rng.uniform(0.3, 1.0)
        bursts.append(Burst(twist, int(rng.integers(3, 150)), stall, bool(rng.random() < STREAM_LOST_FRACTION)))
    return bursts


def pin_and_probe(loop: ClosedLoop, rng: np.random.Generator) -> None:
    """Pin the camera on the floor with a fast turning dive, then probe back inside and along the nearest face."""
    dive = np.concatenate([[*rng.normal(0.0, 0.05, 2), -0.4], rng.normal(0.0, 0.3, 3)])
    for _ in range(PIN_CYCLES):
        loop.cycle(dive)
    distances = face_distances(loop.position, loop.lower, loop.upper)
    normal = FACE_NORMALS[int(np.argmin(distances))]
    loop.probe(-PROBE_SPEED_M_S * normal)
    tangent = np.cross(normal, _unit(rng))
    tangent = allowed_linear(loop.position, tangent / np.linalg.norm(tangent), loop.lower, loop.upper)
    if np.linalg.norm(tangent) > 0.1:
        loop.probe(PROBE_SPEED_M_S * tangent / np.linalg.norm(tangent))


def run_sequence(
    bursts: list[Burst],
    start_q: ArrayLike,
    rng: np.random.Generator,
    limits: SafetyLimits | None = None,
    kinematics: UR5eKinematics | None = None,
) -> SequenceFigures:
    """Run ``bursts`` from ``start_q`` in the closed loop, then :func:`pin_and_probe`.

    Parameters
    ----------
    bursts : list of Burst
    start_q : (6,) array
        Start joint angles, rad.
    rng : numpy Generator
        Draws the pinning dive and the probe directions.
    limits : SafetyLimits, optional
        Default limits if omitted.
    kinematics : UR5eKinematics, optional
        A new default-mount instance if omitted.

    Returns
    -------
    SequenceFigures
    """
    limits = SafetyLimits() if limits is None else limits
    loop = ClosedLoop(start_q, limits, UR5eKinematics() if kinematics is None else kinematics)
    for burst in bursts:
        twist = np.asarray(burst.twist, dtype=float)
        for _ in range(burst.cycles):
            loop.cycle(twist)
        if burst.stall_s > 0.0:
            loop.stall(min(burst.stall_s, limits.command_timeout_s))
        if burst.stream_lost:
            loop.brake(WATCHDOG_BRAKE_CYCLES)
    pin_and_probe(loop, rng)
    return loop.figures


def hostile_twist_figures(
    seeds: int = 20, bursts: int = 25, limits: SafetyLimits | None = None
) -> dict[str, float | int]:
    """Hostile sequences, one per seed (reproducible), through the closed loop.

    Parameters
    ----------
    seeds : int
        Number of sequences; seed ``i`` starts from reference start ``i % 3``.
    bursts : int
        Bursts per sequence (:func:`hostile_bursts`), each followed by the pinning dive and probes.
    limits : SafetyLimits, optional
        Default limits if omitted.

    Returns
    -------
    dict
        ``limit_breach_mm_max``: largest distance beyond any face over all runs, mm (0 if never beyond; target
        <= 1, the tolerance band); ``frozen_at_limit_cycles``: cycles at a face in which a twist with a
        component pointing back inside or along it commanded no camera motion (target 0);
        ``probe_speed_mm_s_min``: smallest final camera speed along a probe twist, mm/s (the probes ask
        for 50; > 0: never stuck);
        ``sequences`` and ``cycles`` run.
    """
    limits = SafetyLimits() if limits is None else limits
    kinematics = UR5eKinematics()
    breach, frozen, cycles, probes = 0.0, 0, 0, []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        figures = run_sequence(
            hostile_bursts(rng, bursts, limits.command_timeout_s),
            REFERENCE_STARTS[seed % len(REFERENCE_STARTS)],
            rng,
            limits,
            kinematics,
        )
        breach = max(breach, figures.breach_max_m)
        frozen += figures.frozen_cycles
        cycles += figures.cycles
        probes.extend(figures.probe_speeds_m_s)
    return {
        "limit_breach_mm_max": round(breach * 1e3, 4),
        "frozen_at_limit_cycles": frozen,
        "probe_speed_mm_s_min": round(min(probes) * 1e3, 4) if probes else 0.0,
        "sequences": seeds,
        "cycles": cycles,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--bursts", type=int, default=25)
    args = parser.parse_args()
    print(json.dumps(hostile_twist_figures(args.seeds, args.bursts), indent=2))


if __name__ == "__main__":
    main()
