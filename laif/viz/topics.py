"""The Foxglove channels of the live view and of exported recordings, in one place.

Topic names do not carry the cell: one view (one ``laif viz``, one exported
file) shows one cell, so the shipped layout (``deploy/foxglove/laif.json``)
works for every cell. Frames: ``base`` is the world (the robot base, SPEC
section 4), the robot's links are named as in the pinocchio model, ``tool0``
is the flange and ``camera`` the camera's OpenCV optical frame.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VizTopic:
    """One Foxglove channel: its topic and its schema's name (``foxglove.*`` or ``laif.*``)."""

    topic: str
    schema: str
    doc: str


TRANSFORMS = VizTopic("/tf", "foxglove.FrameTransforms", "base -> robot links -> tool0 -> camera.")
ROBOT = VizTopic("/robot", "foxglove.SceneUpdate", "The arm as a chain of primitives, one entity per link frame.")
PATHS = VizTopic(
    "/paths", "foxglove.SceneUpdate", "Fused path (per repetition), the model's path, the ground truth when simulated."
)
ELLIPSOIDS = VizTopic("/ellipsoids", "foxglove.SceneUpdate", "P, Q and Sigma at the newest tick, a trail of P.")
OCCLUDER = VizTopic(
    "/occluder", "foxglove.SceneUpdate", "The detected occluders, as spheres where the camera saw them."
)
CALIBRATION = VizTopic("/camera/calibration", "foxglove.CameraCalibration", "The camera's intrinsics: its frustum.")
IMAGE = VizTopic("/camera/image", "foxglove.CompressedImage", "The annotated preview image.")
METRICS = VizTopic("/metrics", "laif.VizMetrics", "Per-tick det P, log det P, log det Q, NEES, error: plottable.")
EVENTS = VizTopic("/events", "foxglove.Log", "Repetition events and the enough-repetitions cue.")

VIZ_TOPICS: tuple[VizTopic, ...] = (TRANSFORMS, ROBOT, PATHS, ELLIPSOIDS, OCCLUDER, CALIBRATION, IMAGE, METRICS, EVENTS)
