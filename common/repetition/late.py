"""Late arrivals: observations that reached fusion after a tick they belonged to was fused.

The live fusion lists each one with the first tick that used it
(:attr:`~laif.common.repetition.fusion.RepetitionFusion.late_arrivals`, in its
status); both replays of a recording apply those decisions instead of deciding
anew from the replay's own timing: ``laif refuse`` and a fusion service in
follow mode (``laif replay`` republishes the recorded status before the
repetition's start).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from laif.common.messages import FingertipObservation

# A late arrival's observation: (camera, seq, stamp_ns); with it, the first tick that may use it.
LateArrival = tuple[str, int, int]


def listed_late_arrivals(details: Mapping[str, Any], skill: str, repetition: int) -> dict[LateArrival, int] | None:
    """Repetition ``repetition``'s late arrivals as a fusion status lists them (``details``: the status's details),
    or None when the status does not list that repetition (or is another skill's fusion).

    Both replays of a recording apply them through :func:`replayed_first_tick`.
    """
    if details.get("skill", skill) != skill:
        return None
    listed = details.get("late_arrivals", {})
    if not isinstance(listed, Mapping) or str(repetition) not in listed:
        return None
    return {(str(c), int(q), int(s)): int(k) for c, q, s, k in listed[str(repetition)]}


def replayed_first_tick(late: Mapping[LateArrival, int], observation: FingertipObservation,
                        after_stop: bool) -> int | None:
    """The first tick that may use ``observation`` in a recorded repetition replayed with its recorded late
    arrivals ``late`` (:func:`listed_late_arrivals`), or None when the live repetition never had it.

    ``after_stop``: the observation arrived after the repetition's recorded ``stopped`` (or ``aborted``) event; the
    live service had ended the repetition by then, so only a listed late arrival (which it did get) counts. Every
    other observation is used from tick 0 on, as the live service did: nothing is decided anew from the replay's
    own timing.
    """
    first_tick = late.get((observation.camera, observation.seq, observation.stamp_ns))
    if first_tick is None:
        return None if after_stop else 0
    return first_tick
