"""When a repetition ends: one ``[end]`` section, evaluated on the data clock (the tick times), and why it ended.

Every end but the operator's is decided here, tick by tick, from what the
repetition has seen; the fusion service, ``laif fuse`` and the offline study
evaluate the same rules on the same ticks, so a recording replays to the same
end. In order of precedence at a tick:

- ``phase_end``: with alignment and a model, the phase belief holds at least
  ``end_probability`` of its mass at the model's end (within
  ``phase.end_radius_m`` of its goal) for ``rest_s`` (the hand rests at the
  goal);
- ``rest``: the hand has rested after it moved (every observation within its
  noise and ``rest_radius_m`` of where they fuse to, :mod:`.rest`): for
  ``rest_end_s`` past ``rest_end_fraction`` of the model (a person whose path
  left the model near its end, beyond their usual spread, ends there, not at
  the time limit; a pause earlier on is a hesitation), or for
  ``first_rest_end_s`` without a model (the first repetition; 0: the operator
  ends it);
- ``model_duration``: on the clock (no alignment) with a model and
  ``at_model_duration``, the model's duration has elapsed;
- ``hand_lost``: no observation of the hand for ``hand_lost_s`` once it was seen;
- ``max_duration``: ``max_duration_factor`` times the model's duration, or
  ``max_duration_s`` without a model.

The operator's stop (``operator``) comes from outside: the caller stops
advancing the tick grid there.

Where the motion ended (:attr:`EndDetector.motion_end_s`) is when the phase
reached the model's end, or the rest began: the repetition's real end, before
the time the end had to hold.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from laif.common.geometry import FloatArray
from laif.common.phase import PhaseEstimate
from laif.common.repetition.rest import is_rest, trailing_rest

EndReason = Literal["operator", "phase_end", "rest", "model_duration", "hand_lost", "max_duration"]

#: What the repetition events say for each end.
END_REASON_TEXT: dict[EndReason, str] = {
    "operator": "operator stop",
    "phase_end": "the model's end reached (hand at rest near its goal)",
    "rest": "the hand came to rest",
    "model_duration": "model duration reached",
    "hand_lost": "hand lost",
    "max_duration": "maximum duration reached",
}


class RepetitionEndSettings(BaseModel):
    """When a repetition ends from its data (besides the operator's stop); see the module docstring."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    on_data: bool = Field(
        default=True,
        description="With alignment: end a repetition when its phase has reached the model's end; "
        "false: only the operator, the hand lost or the maximum duration end it.",
    )
    end_probability: float = Field(
        default=0.7, gt=0, le=1, description="Phase belief mass at the model's end that counts as the end."
    )
    rest_s: float = Field(default=0.3, ge=0, description="How long the end must hold.")
    rest_end_s: float = Field(
        default=2.0,
        ge=0,
        description="With a model: how long the hand must rest, after it moved and past "
        "rest_end_fraction of the model, to end the repetition (when the phase did "
        "not reach the model's end first); 0: never.",
    )
    rest_end_fraction: float = Field(
        default=0.75,
        ge=0,
        le=1,
        description="With a model, a rest ends the repetition only past this fraction "
        "of the model's duration (earlier, it is a hesitation).",
    )
    first_rest_end_s: float = Field(
        default=0.0,
        ge=0,
        description="Without a model (repetition 1): how long the hand must rest, after it "
        "moved, to end the repetition; 0: never (the operator ends it).",
    )
    trim_rest_s: float = Field(
        default=1.0,
        gt=0,
        description="The first repetition's rest at its end, when at least this long, is cut "
        "from the model (its goal is the rest, fused from all of its "
        "observations): a rest in the model would hold every later phase back.",
    )
    rest_radius_m: float = Field(
        default=0.001, gt=0, description="How still a resting hand is, beyond the camera's noise."
    )
    at_model_duration: bool = Field(
        default=True, description="Without alignment: end a repetition when the model's duration has elapsed."
    )
    hand_lost_s: float = Field(
        default=2.0, ge=0, description="No observation of the hand for this long (data clock); 0: never."
    )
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
        self.max_duration_s = (
            settings.max_duration_s if model_duration_s is None else settings.max_duration_factor * model_duration_s
        )
        self._end_since_s: float | None = None
        self._last_seen_s: float | None = None
        self._rest_since_s: float | None = None
        self._moved = False
        self._recent: list[tuple[float, FloatArray, FloatArray]] = []  # (t, point, information), the last 2 windows
        self._phase_s = 0.0
        self.ended_by: EndReason | None = None

    @property
    def motion_end_s(self) -> float | None:
        """When the motion ended (the phase at the model's end, or the rest's start), or None."""
        return self._rest_since_s if self.ended_by == "rest" else self._end_since_s

    def seen(self, t_s: float) -> None:
        """The hand was observed at ``t_s`` (seconds since the start signal)."""
        self._last_seen_s = t_s if self._last_seen_s is None else max(self._last_seen_s, t_s)

    @property
    def _rest_hold_s(self) -> float:
        return self.settings.first_rest_end_s if self.model_duration_s is None else self.settings.rest_end_s

    def located(self, t_s: float, point: FloatArray, information: FloatArray) -> None:
        """An observation's world point (3,) and information (3, 3) at ``t_s``, for the rest."""
        hold = self._rest_hold_s
        if hold <= 0:
            return
        self._recent = [o for o in self._recent if o[0] >= t_s - 2 * hold] + [(t_s, point, information)]
        window = [o for o in self._recent if o[0] >= t_s - hold]
        if len(window) < 3 or window[-1][0] - window[0][0] < 0.8 * hold:
            return
        points, weights = np.array([o[1] for o in window]), np.array([o[2] for o in window])
        if not is_rest(points, weights, self.settings.rest_radius_m):
            self._moved, self._rest_since_s = True, None
        elif self._moved and self._rest_since_s is None:
            # Where, in the last two windows, the hand came to rest.
            points, weights = np.array([o[1] for o in self._recent]), np.array([o[2] for o in self._recent])
            self._rest_since_s = self._recent[trailing_rest(points, weights, self.settings.rest_radius_m)][0]

    def phased(self, estimate: PhaseEstimate) -> None:
        """The phase estimate after an observation (aligned repetitions)."""
        self._phase_s = estimate.phase_s
        if estimate.end_probability < self.settings.end_probability:
            self._end_since_s = None
        elif self._end_since_s is None:
            self._end_since_s = estimate.t_s

    def ended(self, t_s: float) -> EndReason | None:
        """Why the repetition is over at ``t_s`` (seconds since the start signal), or None."""
        reason = self._reason(t_s)
        if reason is not None:
            self.ended_by = reason
        return reason

    def _reason(self, t_s: float) -> EndReason | None:
        s = self.settings
        if self.aligned and s.on_data and self._end_since_s is not None and t_s - self._end_since_s >= s.rest_s:
            return "phase_end"
        hold = self._rest_hold_s
        if (
            s.on_data
            and hold > 0
            and self._rest_since_s is not None
            and t_s - self._rest_since_s >= hold
            and (
                self.model_duration_s is None
                or (self.aligned and self._phase_s >= s.rest_end_fraction * self.model_duration_s)
            )
        ):
            return "rest"
        if (
            not self.aligned
            and self.model_duration_s is not None
            and s.at_model_duration
            and t_s >= self.model_duration_s
        ):
            return "model_duration"
        if s.hand_lost_s > 0 and self._last_seen_s is not None and t_s - self._last_seen_s >= s.hand_lost_s:
            return "hand_lost"
        if t_s >= self.max_duration_s:
            return "max_duration"
        return None
