"""The recorder as a process: after a SIGKILL everything up to the last flushed chunk reads back; the throughput
bench counts every message of its publisher process."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from laif.bench.recording import (
    record_throughput,
    writer_cpu,
)
from laif.common import keys
from laif.common.bus import Bus
from laif.common.recording import (
    DamagedRecordingError,
    McapFile,
)
from support.recording import paced
from support.robot import circling_state
from support.services import laif_process
from support.waiting import wait_for

# -- recording live traffic ----------------------------------------------------------------------


def test_after_a_sigkill_everything_up_to_the_last_flushed_chunk_reads_back(
    tmp_path: Path, zenoh_endpoint: str, open_bus: Callable[[str], Bus]
) -> None:
    path = tmp_path / "killed.mcap"
    with laif_process(
        "record",
        "-o",
        str(path),
        "--connect",
        zenoh_endpoint,
        "--cell",
        "crash",
        "--flush-interval",
        "0.2",
        "--no-queries",
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    ) as process:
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
    recovered = [
        m.decode().stamp_ns - 1_700_000_000_000_000_000 for m in file.messages([keys.ROBOT_STATE.key("crash")])
    ]
    assert recovered == list(range(len(recovered)))  # a gap-free prefix
    older = sum(1 for t in sent_at if t < killed_at - 0.2 - 0.4)  # flush interval + delivery margin
    assert len(recovered) >= older > 400, (len(recovered), older, file.problems)


def test_the_throughput_bench_counts_every_message_of_its_publisher_process() -> None:
    """laif bench recording's figures come from complete files (its speed is the bench's business, not this)."""
    results = record_throughput([2000.0], 0.5, burst=3000)
    paced, burst = results["rates"]
    assert paced["published"] == paced["recorded"] == paced["received"] == 1000 and paced["dropped"] == 0
    assert burst["published"] == burst["recorded"] == 3000 and burst["scene_messages"] > 0
    assert results["record_msgs_per_s"] > 0 and results["record_burst_msgs_per_s"] > 0 and results["record_foxglove"]
    assert writer_cpu(messages=500, repeats=1)["record_writer_cpu_us_per_msg"] > 0
