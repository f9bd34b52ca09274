"""The unit tier's rule holds (tests/unit/conftest.py): a unit test that opens a session or starts a process fails."""

from __future__ import annotations

import multiprocessing
import os
import subprocess
import sys

import pytest

from laif.common.bus import ZenohSettings, free_loopback_endpoint, open_session, router
from unit.conftest import TierViolation


def test_a_zenoh_session_is_refused() -> None:
    with pytest.raises(TierViolation, match="Zenoh session"):
        open_session(ZenohSettings(mode="peer", connect=[]))


def test_a_router_is_refused() -> None:
    with pytest.raises(TierViolation, match="Zenoh session"), router([free_loopback_endpoint()]):
        pass


@pytest.mark.parametrize(
    "start",
    [
        lambda: subprocess.run([sys.executable, "-c", "pass"], check=True),
        lambda: subprocess.Popen([sys.executable, "-c", "pass"]),
        lambda: subprocess.check_output(["true"]),
        lambda: os.fork(),
    ],
    ids=["run", "Popen", "check_output", "fork"],
)
def test_a_process_is_refused(start: object) -> None:
    with pytest.raises(TierViolation, match="process"):
        start()  # type: ignore[operator]


def test_a_multiprocessing_process_is_refused() -> None:
    process = multiprocessing.get_context("spawn").Process(target=print)
    with pytest.raises(TierViolation, match="process"):
        process.start()
