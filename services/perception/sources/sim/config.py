"""Settings of the simulated camera: the human's path and timing, the camera noise, the occluder."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

from laif.common.human import HumanSettings
from laif.common.messages import CameraNoise
from laif.common.reference import PIVOT_M
from laif.common.scene import DEPTH_HOLE_PROBABILITY, SIMULATED_NOISE, TablePath

if TYPE_CHECKING:
    from laif.services.perception.sources.base import FrameSource

Vec3 = tuple[float, float, float]


class SimOccluder(BaseModel):
    """A fruit-sized sphere. Without ``centre_m`` it is placed as in the offline experiment
    (:func:`laif.common.scene.place_occluder`): ``offset_m`` from the middle of the path towards the
    first repetition's start pose of the camera, so it hides part of the stroke from there."""

    model_config = ConfigDict(extra="forbid")

    centre_m: Vec3 | None = None
    radius_m: float = Field(default=0.035, gt=0)
    offset_m: float = Field(default=0.12, gt=0)


class SimCameraPose(BaseModel):
    """A fixed camera pose looking at ``look_at_m`` (used while no robot state has arrived)."""

    model_config = ConfigDict(extra="forbid")

    position_m: Vec3
    look_at_m: Vec3 = PIVOT_M


class SimSourceConfig(BaseModel):
    """The simulated camera: a fingertip drawing a path on a table, seen from the camera pose of the latest
    robot state (or ``static_camera`` until one arrives), at ``rate_hz``.

    Repetitions start on the fusion's ``started`` repetition events
    (``trigger = "repetition_event"``; the human rests at the start of the path
    in between) or one after another (``trigger = "loop"``, ``rest_s`` between).
    Repetition ``r`` (from 1) is the ``r``-th demonstration of the ``human``
    section (:func:`laif.common.human.demonstrations`, the person of
    ``laif simulate paper3d``), drawn from its own stream of ``seed``, so the
    camera noise does not depend on the human and repetition ``r`` of a seed is
    always the same person-repetition, whatever the timing of the events. A
    negative start delay means the fingertip is already moving at the start
    event. The ground truth (the true fingertip) goes to its own key.
    """

    model_config = ConfigDict(extra="forbid")

    type: Literal["sim"] = "sim"
    rate_hz: float = Field(default=15.0, gt=0, le=1000)
    seed: int = Field(default=0, ge=0, description="Seeds the camera noise and, on a separate stream, the human.")
    path: TablePath = Field(default_factory=TablePath)
    noise: CameraNoise = Field(
        default=SIMULATED_NOISE,
        description="What the simulated camera really does (the noise fusion assumes is set in fusion).",
    )
    depth_hole_probability: float = Field(
        default=DEPTH_HOLE_PROBABILITY,
        ge=0,
        le=1,
        description="The chance that a frame's depth at the fingertip is a hole.",
    )
    occluder: SimOccluder | None = None
    trigger: Literal["repetition_event", "loop"] = "repetition_event"
    human: HumanSettings = Field(default_factory=HumanSettings)
    rest_s: float = Field(default=2.0, ge=0)
    static_camera: SimCameraPose | None = None

    def create(self) -> FrameSource:
        from laif.services.perception.sources.sim.source import SimSource

        return SimSource(self)
