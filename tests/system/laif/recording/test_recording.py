"""The recorder as a process: after a SIGKILL everything up to the last flushed chunk reads back."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from laif.common import keys
from laif.common.bus import Bus
from laif.common.recording import DamagedRecordingError, McapFile
from support.robot import circling_state
from support.services import laif_process
from support.waiting import wait_for

# -- recording live traffic ----------------------------------------------------------------------


def paced(rate_hz: float, seconds: float, publish: Callable[[int], None]) -> int:
    """Call ``publish(i)`` at ``rate_hz`` for ``seconds`` (the pipeline's rates: the recorder must keep up)."""
    count, began = 0, time.monotonic()
    while (elapsed := time.monotonic() - began) < seconds:
        while count < int(elapsed * rate_hz) + 1:
            publish(count)
            count += 1
        time.sleep(0.001)  # the pacing's resolution
    return count


def test_after_a_sigkill_everything_up_to_the_last_flushed_chunk_reads_back(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    path = tmp_path / "killed.mcap"
    with laif_process("record", "-o", str(path), "--connect", zenoh_endpoint, "--cell", "crash", "--flush-interval",
                      "0.2", "--no-queries", stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                      start_new_session=True) as process:
        bus = open_bus("crash")
        probe = bus.session.declare_publisher("laif/crash/probe")

        def recording() -> bool:
            assert process.poll() is None, "the recorder ended"
            probe.put(b'{"probe": true}')
            return path.exists() and bool(McapFile(path).scan().channels)  # subscribed and flushing

        assert wait_for(recording, 20.0, poll_s=0.05)
        states = bus.publisher(keys.ROBOT_STATE.key("crash"))
        sent_at: list[float] = []

        def put(i: int) -> None:
            states.put(circling_state(1_700_000_000_000_000_000 + i, i * 0.002))
            sent_at.append(time.monotonic())

        paced(500.0, 1.5, put)
        killed_at = time.monotonic()
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=10)
    with pytest.raises(DamagedRecordingError, match="no footer"):
        list(McapFile(path, strict=True).messages())
    file = McapFile(path)
    recovered = [m.decode().stamp_ns - 1_700_000_000_000_000_000 for m in file.messages([keys.ROBOT_STATE.key("crash")])]
    assert recovered == list(range(len(recovered)))  # a gap-free prefix
    older = sum(1 for t in sent_at if t < killed_at - 0.2 - 0.4)  # flush interval + delivery margin
    assert len(recovered) >= older > 400, (len(recovered), older, file.problems)
