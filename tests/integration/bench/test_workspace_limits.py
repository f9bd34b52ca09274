"""The hostile-twist bench (laif.bench.workspace_limits): the safety chain in closed loop with the simulated UR5e
under hostile twists and host stalls never takes the camera through the workspace band nor freezes it."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from laif.bench.workspace_limits import (
    FACE_NORMALS,
    PIN_CYCLES,
    PROBE_CYCLES,
    PROBE_SPEED_M_S,
    Burst,
    ClosedLoop,
    allowed_linear,
    face_distances,
    hostile_twist_figures,
)
from laif.common.reference import REFERENCE_STARTS
from laif.common.workspace import WORKSPACE_TOLERANCE_M
from laif.services.robot_bridge.kinematics import UR5eKinematics
from laif.services.robot_bridge.safety import SafetyLimits

# --- the safety chain at the workspace limits, in closed loop with the sim backend ----------------------

LIMITS = SafetyLimits()
# One instance for every example: hypothesis runs them in one thread, and a fixture would be function-scoped.
KINEMATICS = UR5eKinematics()

unit_vectors = (
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)
    .map(np.array)
    .filter(lambda u: np.linalg.norm(u) > 0.1)
    .map(lambda u: u / np.linalg.norm(u))
)


@st.composite
def hostile_bursts(draw: st.DrawFn) -> Burst:
    """A fast dive, a fast rotation, both, or any direction; then maybe a stall of up to the command timeout."""
    kind = draw(st.sampled_from(["dive", "spin", "dive and spin", "any"]))
    direction, axis = draw(unit_vectors), draw(unit_vectors)
    speed, spin = draw(st.floats(0.05, 1.0)), draw(st.floats(0.0, 3.0))
    if kind == "any":
        v = speed * direction
    elif kind == "spin":
        v = 0.03 * speed * direction
    else:
        v = np.array([0.3 * direction[0], 0.3 * direction[1], -1.0]) * max(speed, 0.2)
    omega = spin * axis if kind != "dive" else 0.3 * spin * axis
    stall = draw(st.one_of(st.just(0.0), st.floats(0.0, LIMITS.command_timeout_s), st.just(LIMITS.command_timeout_s)))
    return Burst(np.concatenate([v, omega]), draw(st.integers(1, 120)), stall)


def probe_speed(loop: ClosedLoop, v: np.ndarray) -> float:
    """Hold the linear twist ``v``; every cycle must command camera motion. Returns the final speed along ``v``."""
    for _ in range(PROBE_CYCLES):
        velocity = loop.cycle(np.concatenate([v, np.zeros(3)]))
        assert np.linalg.norm(velocity) > 1e-6, f"frozen at {loop.position} for the twist {v}"
    return float(velocity @ v / np.linalg.norm(v))


@settings(max_examples=15, deadline=None)
@given(
    st.sampled_from(REFERENCE_STARTS), st.lists(hostile_bursts(), min_size=1, max_size=12), unit_vectors, unit_vectors
)
def test_hostile_twists_and_stalls_never_take_the_camera_through_the_band_nor_freeze_it(
    start: tuple[float, ...], bursts: list[Burst], pin_axis: np.ndarray, along: np.ndarray
) -> None:
    """The issue 12 sequence, generalised: bursts of fast dives and rotations, each maybe followed by a stall of
    the loop of up to the command timeout while the arm goes on (before the fix: 13.8 mm below the floor, then
    every twist gave zero motion). Then the camera is pinned on the floor by a turning dive, and twists back
    inside and along the nearest face must move it."""
    loop = ClosedLoop(start, LIMITS, KINEMATICS)
    for burst in bursts:
        for _ in range(burst.cycles):
            loop.cycle(burst.twist)
        loop.stall(burst.stall_s)
    assert loop.figures.breach_max_m <= WORKSPACE_TOLERANCE_M
    assert loop.figures.frozen_cycles == 0
    dive = np.concatenate([[0.0, 0.0, -0.4], 0.3 * pin_axis])
    for _ in range(PIN_CYCLES):
        loop.cycle(dive)
    normal = FACE_NORMALS[int(np.argmin(face_distances(loop.position, loop.lower, loop.upper)))]
    # Once the arm has turned round (the acceleration limit), the camera goes where the probe asks: at its speed
    # but near a singularity, where the damping slows any motion (to 2 mm/s at the folded elbow, q3 = pi).
    assert probe_speed(loop, -PROBE_SPEED_M_S * normal) > 0.0
    tangent = allowed_linear(loop.position, np.cross(normal, along), loop.lower, loop.upper)
    if np.linalg.norm(tangent) > 0.1:
        assert probe_speed(loop, PROBE_SPEED_M_S * tangent / np.linalg.norm(tangent)) > 0.0
    assert loop.figures.breach_max_m <= WORKSPACE_TOLERANCE_M
    assert loop.figures.frozen_cycles == 0


def test_hostile_twist_bench_meets_its_targets() -> None:
    figures = hostile_twist_figures(seeds=3, bursts=10)
    assert figures["limit_breach_mm_max"] <= 1e3 * WORKSPACE_TOLERANCE_M
    assert figures["frozen_at_limit_cycles"] == 0
    assert figures["probe_speed_mm_s_min"] > 0.0
