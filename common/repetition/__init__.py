"""One repetition, from observations to the trained model, without Zenoh (see :mod:`.fusion`)."""

from laif.common.repetition.end import END_REASON_TEXT, EndDetector, EndReason, RepetitionEndSettings
from laif.common.repetition.fusion import (
    PoseLookup,
    RepetitionFusion,
    RepetitionTrace,
    camera_pose_lookup,
    compile_alignment,
    phase_model_of,
)
from laif.common.repetition.late import NOTHING_RECORDED, LateArrival, RecordedDecisions, listed_decisions
from laif.common.repetition.settings import CameraMount, RepetitionSettings
from laif.common.repetition.training import min_training_ticks, train

__all__ = [
    "END_REASON_TEXT",
    "NOTHING_RECORDED",
    "CameraMount",
    "EndDetector",
    "EndReason",
    "LateArrival",
    "PoseLookup",
    "RecordedDecisions",
    "RepetitionEndSettings",
    "RepetitionFusion",
    "RepetitionSettings",
    "RepetitionTrace",
    "camera_pose_lookup",
    "compile_alignment",
    "phase_model_of",
    "listed_decisions",
    "min_training_ticks",
    "train",
]
