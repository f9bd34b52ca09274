"""When a repetition ends: one ``[end]`` section, evaluated on the data clock (the tick times), and why it ended.

Every end but the operator's is decided here, tick by tick, from what the
repetition has seen; the fusion service, ``laif refuse`` and the offline study
evaluate the same rules on the same ticks, so a recording replays to the same
end. In order of precedence at a tick:

- ``phase_end``: with alignment and a model, the phase belief holds at least
  ``end_probability`` of its mass at the model's end (within
  ``phase.end_radius_m`` of its goal) for ``rest_s`` (the hand rests at the
  goal);
- ``model_duration``: on the clock (no alignment) with a model and
  ``at_model_duration``, the model's duration has elapsed;
- ``hand_lost``: no observation of the hand for ``hand_lost_s`` once it was seen;
- ``max_duration``: ``max_duration_factor`` times the model's duration, or
  ``max_duration_s`` without a model.

The operator's stop (``operator``) comes from outside: the caller stops
advancing the tick grid there.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from laif.common.phase import PhaseEstimate

EndReason = Literal["operator", "phase_end", "model_duration", "hand_lost", "max_duration"]

#: What the repetition events say for each end.
END_REASON_TEXT: dict[EndReason, str] = {
    "operator": "operator stop",
    "phase_end": "the model's end reached (hand at rest near its goal)",
    "model_duration": "model duration reached",
    "hand_lost": "hand lost",
    "max_duration": "maximum duration reached",
}


class RepetitionEndSettings(BaseModel):
    """When a repetition ends from its data (besides the operator's stop); see the module docstring."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    on_data: bool = Field(
        default=True, description="With alignment: end a repetition when its phase has reached the model's end; "
                                  "false: only the operator, the hand lost or the maximum duration end it.")
    end_probability: float = Field(default=0.7, gt=0, le=1,
                                   description="Phase belief mass at the model's end that counts as the end.")
    rest_s: float = Field(default=0.3, ge=0, description="How long the end must hold.")
    at_model_duration: bool = Field(
        default=True, description="Without alignment: end a repetition when the model's duration has elapsed.")
    hand_lost_s: float = Field(default=2.0, ge=0,
                               description="No observation of the hand for this long (data clock); 0: never.")
    max_duration_factor: float = Field(default=2.5, gt=1, description="Longest repetition, times the model's.")
    max_duration_s: float = Field(default=30.0, gt=0, description="Longest repetition without a model.")


class EndDetector:
    """Says when a repetition is over, by the rules of the module docstring.

    Parameters
    ----------
    settings : the criteria.
    model_duration_s : the model's duration ``T``; None without a model (the first repetition).
    aligned : whether the repetition is placed in the model by its phase (else on the clock).
    """

    def __init__(self, settings: RepetitionEndSettings, model_duration_s: float | None, aligned: bool) -> None:
        self.settings = settings
        self.model_duration_s = model_duration_s
        self.aligned = aligned and model_duration_s is not None
        self.max_duration_s = (settings.max_duration_s if model_duration_s is None
                               else settings.max_duration_factor * model_duration_s)
        self._end_since_s: float | None = None
        self._last_seen_s: float | None = None

    def seen(self, t_s: float) -> None:
        """The hand was observed at ``t_s`` (seconds since the start signal)."""
        self._last_seen_s = t_s if self._last_seen_s is None else max(self._last_seen_s, t_s)

    def phased(self, estimate: PhaseEstimate) -> None:
        """The phase estimate after an observation (aligned repetitions)."""
        if estimate.end_probability < self.settings.end_probability:
            self._end_since_s = None
        elif self._end_since_s is None:
            self._end_since_s = estimate.t_s

    def ended(self, t_s: float) -> EndReason | None:
        """Why the repetition is over at ``t_s`` (seconds since the start signal), or None."""
        s = self.settings
        if (self.aligned and s.on_data and self._end_since_s is not None
                and t_s - self._end_since_s >= s.rest_s):
            return "phase_end"
        if (not self.aligned and self.model_duration_s is not None and s.at_model_duration
                and t_s >= self.model_duration_s):
            return "model_duration"
        if s.hand_lost_s > 0 and self._last_seen_s is not None and t_s - self._last_seen_s >= s.hand_lost_s:
            return "hand_lost"
        if t_s >= self.max_duration_s:
            return "max_duration"
        return None
