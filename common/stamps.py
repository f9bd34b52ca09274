"""One check of a message's stamp against this host's clock: commands, twists and observations alike.

The robot bridge refuses a command or twist stamped further than its bound from
its clock in either direction (``loop.max_stamp_offset_s``); fusion and the
viewpoint refuse an observation stamped further than their bound in the
*future* (``max_future_stamp_s``) -- an old observation is legitimate (a late
arrival, a replay), one from the future is a wrong clock or a forged stamp,
and fused it would move the tick grid or the pose lookup past real time. The
callers count and log (rate-limited) what this refuses.
"""

from __future__ import annotations

import time

#: The default bound, s: the lab's clocks are synchronised (chrony, about 1 ms apart); well above that plus the
#: network delay.
DEFAULT_MAX_STAMP_OFFSET_S = 0.5


def stamp_problem(
    stamp_ns: int, bound_s: float, setting: str, *, future_only: bool = False, now_ns: int | None = None
) -> str | None:
    """Why ``stamp_ns`` is not believable on this host's clock (a sentence naming ``setting``), or ``None``.

    ``future_only``: only a stamp more than ``bound_s`` ahead of the clock is refused.
    """
    offset_s = (stamp_ns - (time.time_ns() if now_ns is None else now_ns)) * 1e-9
    if offset_s <= bound_s and (future_only or offset_s >= -bound_s):
        return None
    return (
        f"stamp_ns {stamp_ns} is {offset_s:+.3g} s from this host's clock, beyond the "
        f"{bound_s} s of setting {setting} (clocks not synchronised?)"
    )
