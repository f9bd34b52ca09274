"""The simulated scene of SPEC section 5: a fingertip drawing a path on a table, a fruit-sized occluder,
and an RGB-D camera that sees them through the pinhole model with noise, depth holes and a field of view.

World frame = robot base; the table top is the plane z = 0. Everything here is
pure: the caller owns the random generator, so runs are deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from laif.common.covariance import project
from laif.common.dmp import smoothstep5
from laif.common.geometry import FloatArray, look_at_rotation
from laif.common.messages import CameraIntrinsics, CameraNoise
from laif.common.occlusion import Box, is_occluded
from laif.common.reference import PIVOT_M, CameraStart


class TablePath(BaseModel):
    """A wavy stroke across the table around ``centre_m`` with minimum-jerk timing.

    The human may start late (``start_delay_s``) and move at another pace
    (``speed``: 1.2 is 20 % faster); before the start and after the end the
    fingertip rests at the path's ends. The simulated camera's ``path`` section.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    centre_m: tuple[float, float, float] = PIVOT_M
    length_m: float = Field(default=0.30, gt=0)
    wiggle_m: float = 0.06
    height_m: float = 0.01
    duration_s: float = Field(default=8.0, gt=0)

    def position(self, t: FloatArray, start_delay_s: float = 0.0, speed: float = 1.0) -> FloatArray:
        """Fingertip position at times ``t`` (N,) since the repetition start -> (N, 3) metres."""
        return self.at_fraction((np.asarray(t, dtype=float) - start_delay_s) * speed / self.duration_s)

    def at_fraction(self, u: FloatArray) -> FloatArray:
        """Fingertip position at fractions ``u`` (N,) of the duration (clipped to [0, 1]) -> (N, 3) metres."""
        s = smoothstep5(u)
        cx, cy, cz = self.centre_m
        return np.stack(
            [
                cx + self.length_m * (s - 0.5),
                cy + self.wiggle_m * np.sin(2.0 * np.pi * s),
                cz + self.height_m + 0.5 * self.height_m * np.sin(np.pi * s),
            ],
            axis=-1,
        )


@dataclass(frozen=True)
class Sphere:
    """A fruit-sized occluder."""

    centre_m: tuple[float, float, float]
    radius_m: float = 0.035


#: What the simulated camera really does by default (the fusion's noise *model* is set separately): a few pixels
#: of detector noise and 1.5 cm of depth noise, about a ZED 2's at half a metre.
SIMULATED_NOISE = CameraNoise(sigma_u_px=3.0, sigma_v_px=3.0, sigma_depth_m=0.015)
#: The chance that a frame's depth at the fingertip is a hole (NaN), like the ZED's depth spikes.
DEPTH_HOLE_PROBABILITY = 0.05


@dataclass(frozen=True)
class SimulatedView:
    """One simulated camera frame of the fingertip.

    ``pixel`` is None when the fingertip is outside the image or behind the
    camera; ``depth_m`` is NaN for a depth hole. ``hidden`` is the ground
    truth (the occluder is in the way); ``occluded`` is what the detector
    rule says from the boxes and depths.
    """

    pixel: FloatArray | None
    depth_m: float
    occluded: bool
    hidden: bool
    boxes: tuple[Box, ...] = field(default_factory=tuple)


def ray_sphere_entry(origin: FloatArray, direction: FloatArray, sphere: Sphere) -> float:
    """Distance along the unit ``direction`` (3,) from ``origin`` (3,) to the sphere's surface, or inf."""
    offset = np.asarray(origin, dtype=float) - np.asarray(sphere.centre_m)
    b = float(offset @ direction)
    c = float(offset @ offset) - sphere.radius_m**2
    discriminant = b * b - c
    if discriminant < 0.0:
        return float("inf")
    entry = -b - np.sqrt(discriminant)
    return float(entry) if entry > 0.0 else float("inf")


def sphere_box(
    sphere: Sphere, camera_position: FloatArray, camera_rotation: FloatArray, intrinsics: CameraIntrinsics
) -> Box | None:
    """The detector box of the sphere (its projected extent) with the depth at the box centre."""
    centre_c = camera_rotation.T @ (np.asarray(sphere.centre_m) - camera_position)
    if centre_c[2] <= sphere.radius_m:
        return None
    u, v = project(centre_c, intrinsics)
    # Half-extent of the silhouette of a sphere seen at distance d: f r / sqrt(d^2 - r^2).
    distance = float(np.linalg.norm(centre_c))
    half_u = intrinsics.fx_px * sphere.radius_m / np.sqrt(distance**2 - sphere.radius_m**2)
    half_v = intrinsics.fy_px * sphere.radius_m / np.sqrt(distance**2 - sphere.radius_m**2)
    # The ray through the centre meets the surface at distance d - r.
    depth = (distance - sphere.radius_m) * centre_c[2] / distance
    return Box(u - half_u, v - half_v, u + half_u, v + half_v, float(depth))


def view_fingertip(
    fingertip_world: FloatArray,
    camera_position: FloatArray,
    camera_rotation: FloatArray,
    intrinsics: CameraIntrinsics,
    noise: CameraNoise,
    rng: np.random.Generator,
    occluder: Sphere | None = None,
    depth_hole_probability: float = DEPTH_HOLE_PROBABILITY,
) -> SimulatedView:
    """Simulate one frame: pixel and depth noise, depth holes, field of view, occluder depth, detector rule."""
    point_c = camera_rotation.T @ (np.asarray(fingertip_world, dtype=float) - camera_position)
    if point_c[2] <= 0.0:
        return SimulatedView(None, float("nan"), False, False)
    pixel = project(point_c, intrinsics) + rng.normal(0.0, (noise.sigma_u_px, noise.sigma_v_px), 2)
    if not (0.0 <= pixel[0] < intrinsics.width_px and 0.0 <= pixel[1] < intrinsics.height_px):
        return SimulatedView(None, float("nan"), False, False)
    depth = float(point_c[2])
    hidden = False
    boxes: tuple[Box, ...] = ()
    if occluder is not None:
        distance = float(np.linalg.norm(point_c))
        entry = ray_sphere_entry(camera_position, camera_rotation @ point_c / distance, occluder)
        if entry < distance:
            # The depth camera sees the occluder's surface, not the fingertip.
            hidden = True
            depth = entry * point_c[2] / distance
        box = sphere_box(occluder, camera_position, camera_rotation, intrinsics)
        boxes = () if box is None else (box,)
    depth += float(rng.normal(0.0, noise.sigma_depth_m))
    if rng.random() < depth_hole_probability:
        depth = float("nan")
    occluded = is_occluded(float(pixel[0]), float(pixel[1]), None if np.isnan(depth) else depth, boxes)
    return SimulatedView(pixel, depth, occluded, hidden, boxes)


def place_occluder(path: TablePath, first_start: CameraStart, radius_m: float, offset_m: float) -> Sphere:
    """A sphere between the first start pose and the middle of the path, hiding part of the stroke.

    Parameters
    ----------
    path : TablePath
    first_start : CameraStart
        The camera's start pose of repetition 1 (about :data:`PIVOT_M`).
    radius_m : float
    offset_m : float
        From the middle of the path towards that camera, m.
    """
    pivot = np.asarray(PIVOT_M)
    middle = path.position(np.array([path.duration_s / 2]))[0]
    camera, _ = first_start.pose(pivot)
    towards_camera = (camera - middle) / np.linalg.norm(camera - middle)
    return Sphere(tuple(middle + offset_m * towards_camera), radius_m)


def circling_camera_pose(t: float) -> tuple[FloatArray, FloatArray]:
    """A camera circling slowly about :data:`PIVOT_M` 0.4 m above it, looking at it, ``t`` seconds in.

    The camera motion of the synthetic sessions of the benchmarks and the tests.

    Returns
    -------
    Camera position (3,) and world-from-camera rotation (3, 3).
    """
    pivot = np.asarray(PIVOT_M)
    angle = 3.4 + 0.2 * t
    position = pivot + np.array([0.35 * np.cos(angle), 0.35 * np.sin(angle), 0.4])
    return position, look_at_rotation(position, pivot)
