"""When a repetition ends from its data: the criteria (:class:`RepetitionEndSettings`) and the detector."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from laif.common.phase import PhaseEstimate

EndReason = Literal["phase_end", "hand_lost", "max_duration"]


class RepetitionEndSettings(BaseModel):
    """When a repetition ends from its data (besides the operator's stop)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    end_probability: float = Field(default=0.7, gt=0, le=1,
                                   description="Phase belief mass at the model's end that counts as the end.")
    rest_s: float = Field(default=0.3, ge=0, description="How long the end must hold.")
    hand_lost_s: float = Field(default=2.0, gt=0, description="No observation of the hand for this long.")
    max_duration_factor: float = Field(default=2.5, gt=1, description="Longest repetition, times the model's.")


class EndDetector:
    """Says when a repetition is over: the phase at the model's end for ``rest_s``, the hand unseen for
    ``hand_lost_s`` (once it was seen), or ``max_duration_factor`` times the model's duration.

    Parameters
    ----------
    settings : the criteria.
    model_duration_s : the model's duration ``T``.
    """

    def __init__(self, settings: RepetitionEndSettings, model_duration_s: float) -> None:
        self.settings = settings
        self.max_duration_s = settings.max_duration_factor * model_duration_s
        self._end_since_s: float | None = None
        self._last_seen_s: float | None = None

    def observed(self, estimate: PhaseEstimate) -> None:
        """An observation of the hand and the phase estimate after it."""
        self._last_seen_s = estimate.t_s
        if estimate.end_probability < self.settings.end_probability:
            self._end_since_s = None
        elif self._end_since_s is None:
            self._end_since_s = estimate.t_s

    def ended(self, t_s: float) -> EndReason | None:
        """Why the repetition is over at ``t_s`` (seconds since the start signal), or None."""
        if self._end_since_s is not None and t_s - self._end_since_s >= self.settings.rest_s:
            return "phase_end"
        if self._last_seen_s is not None and t_s - self._last_seen_s >= self.settings.hand_lost_s:
            return "hand_lost"
        if t_s >= self.max_duration_s:
            return "max_duration"
        return None
