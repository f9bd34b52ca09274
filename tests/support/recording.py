"""Recording test helpers the tiers share: every sample message written on its key, and publishing paced at
the pipeline's rates."""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from pathlib import Path

from laif.common import keys
from laif.common.messages import Message
from laif.common.recording import RecordingWriter
from laif.common.samples import sample_messages

CELL = "rec"


def topic_key(message: Message) -> str | None:
    """The key a sample message travels on: its published topic or the queryable it is the reply of.

    Query requests (robot and repetition commands) are not traffic a recorder sees: None.
    """
    matching = [t for t in keys.TOPICS if t.kind == "publish" and t.model is type(message)]
    matching += [t for t in keys.TOPICS if t.kind == "query" and t.reply is type(message)]
    return matching[0].key(CELL, camera="cam0", skill="s", repetition=1, service="fusion") if matching else None


def write_samples(output: io.BytesIO | Path, copies: int = 3, chunk_size: int = 1 << 20) -> list[tuple[str, Message]]:
    written = []
    with RecordingWriter(output, chunk_size=chunk_size) as writer:
        for copy in range(copies):
            for message in sample_messages(covariance_ticks=50).values():
                key = topic_key(message)
                if key is None:
                    continue
                kind = "publish" if keys.topic_for_key(key) is not None else "reply"
                writer.write_message(key, message, log_time_ns=message.stamp_ns + 1000 * (copy + 1), kind=kind)
                written.append((key, message))
        writer.add_metadata("laif.recording", {"software": "laif", "cell": CELL, "keys": [f"laif/{CELL}/**"]})
    return written


def paced(rate_hz: float, seconds: float, publish: Callable[[int], None]) -> int:
    """Call ``publish(i)`` exactly ``rate_hz * seconds`` times, at ``rate_hz`` (the pipeline's rates).

    The count does not depend on the machine's load: a late wake-up publishes what was due in one go. (It
    used to stop at ``seconds`` of wall time: a last sleep overshooting by 28 ms under CI load sent 1486
    states instead of 1500 -- the "14 lost states" that the recorder had never been sent.)
    """
    total, count, began = round(rate_hz * seconds), 0, time.monotonic()
    while count < total:
        due = min(total, int((time.monotonic() - began) * rate_hz) + 1)
        while count < due:
            publish(count)
            count += 1
        if count < total:
            time.sleep(0.001)  # the pacing's resolution
    return count
