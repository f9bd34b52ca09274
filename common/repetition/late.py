"""Late arrivals: observations that reached fusion after a tick they belonged to was fused.

The live fusion lists each one with the first tick that used it
(:attr:`~laif.common.repetition.fusion.RepetitionFusion.late_arrivals`) and, per
camera, the newest observation it received
(:attr:`~laif.common.repetition.fusion.RepetitionFusion.received_through_ns`),
in its status; both replays of a recording apply those decisions instead of
deciding anew from the replay's own timing: ``laif fuse`` and a fusion service
in follow mode (``laif replay`` republishes the recorded status before the
repetition's start).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from laif.common.messages import FingertipObservation

# A late arrival's observation: (camera, seq, stamp_ns); with it, the first tick that may use it.
LateArrival = tuple[str, int, int]


@dataclass(frozen=True)
class RecordedDecisions:
    """What the live fusion decided from its own timing for one repetition, as its status lists them.

    ``late``: each late arrival's first tick. ``received_through_ns``: per camera, the capture stamp of the
    newest observation the live repetition received before it ended (observations of one camera arrive in
    capture order, so exactly those stamped at or before it were received); None for a recording made before
    the status listed it, where the arrival after the recorded ``stopped`` event stands in (the recorder may
    receive an observation after that event although fusion got it before).
    """

    late: Mapping[LateArrival, int]
    received_through_ns: Mapping[str, int] | None = None

    def first_tick(self, observation: FingertipObservation, after_stop: bool) -> int | None:
        """The first tick that may use ``observation`` when the repetition is replayed, or None when the live
        repetition never had it.

        ``after_stop``: the observation arrived after the repetition's recorded ``stopped`` (or ``aborted``)
        event (used only without ``received_through_ns``). A listed late arrival is used from its first tick;
        every other observation the live repetition had, from tick 0 on: nothing is decided anew from the
        replay's own timing.
        """
        first_tick = self.late.get((observation.camera, observation.seq, observation.stamp_ns))
        if first_tick is not None:
            return first_tick
        if self.received_through_ns is None:
            return None if after_stop else 0
        through = self.received_through_ns.get(observation.camera)
        return 0 if through is not None and observation.stamp_ns <= through else None


NOTHING_RECORDED = RecordedDecisions({})


def listed_decisions(details: Mapping[str, Any], skill: str, repetition: int) -> RecordedDecisions | None:
    """Repetition ``repetition``'s decisions as a fusion status lists them (``details``: the status's details),
    or None when the status does not list that repetition (or is another skill's fusion)."""
    if details.get("skill", skill) != skill:
        return None
    listed = details.get("late_arrivals", {})
    if not isinstance(listed, Mapping) or str(repetition) not in listed:
        return None
    late = {(str(c), int(q), int(s)): int(k) for c, q, s, k in listed[str(repetition)]}
    received = details.get("received_through_ns", {})
    through = received.get(str(repetition)) if isinstance(received, Mapping) else None
    if not isinstance(through, Mapping):
        return RecordedDecisions(late)
    return RecordedDecisions(late, {str(camera): int(stamp) for camera, stamp in through.items()})
