"""Settings of the perception service (TOML + ``LAIF_PERCEPTION__...`` environment overrides)."""

from __future__ import annotations

from pydantic import Field, field_validator

from laif.common.messages import CameraIntrinsics, CameraNoise, Name
from laif.common.service import ServiceSettings
from laif.services.perception.depth import DepthSettings
from laif.services.perception.hands import HandSettings
from laif.services.perception.occluders import OccluderSettings
from laif.services.perception.preview import PreviewSettings
from laif.services.perception.sources import SimSourceConfig, SourceConfig


class PerceptionSettings(ServiceSettings):
    """One camera's perception: the source, the fingertip and occluder stages, depth reading, preview.

    ``intrinsics`` overrides the source's own (RealSense and ZED report theirs);
    the other sources use it or, unset, the ZED 2 HD720 values of SPEC
    section 2, scaled to the image size when ``scale_intrinsics`` is true.
    """

    camera: Name = Field(default="cam0", description="Camera name (key chunk of the fingertip topic).")
    frame_id: str | None = Field(
        default=None, max_length=128, description="Optical frame name of the observations (default <camera>_optical)."
    )
    source: SourceConfig = Field(default_factory=SimSourceConfig)
    intrinsics: CameraIntrinsics | None = None
    scale_intrinsics: bool = True
    hand: HandSettings = Field(default_factory=HandSettings)
    occluders: OccluderSettings = Field(default_factory=OccluderSettings)
    depth: DepthSettings = Field(default_factory=DepthSettings)
    preview: PreviewSettings = Field(default_factory=PreviewSettings)
    noise: CameraNoise | None = Field(
        default=None,
        description="The camera's pixel and depth noise as `laif calibrate noise` identified it "
        "(a fingertip held still): every observation carries it, and fusion and the "
        "viewpoint use it instead of their assumed (conservative) noise.",
    )

    @field_validator("noise")
    @classmethod
    def _positive_noise(cls, noise: CameraNoise | None) -> CameraNoise | None:
        if noise is not None and not noise.is_positive():
            raise ValueError("an identified noise must be positive in every std")
        return noise

    @property
    def optical_frame(self) -> str:
        return self.frame_id or f"{self.camera}_optical"
