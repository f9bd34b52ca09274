"""Polling for a condition in tests that talk to other threads or processes."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(condition: Callable[[], bool], timeout_s: float = 10.0, poll_s: float = 0.01) -> bool:
    """True as soon as ``condition()`` holds, False if it still does not after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return condition()


def holds_throughout(condition: Callable[[], bool], duration_s: float, poll_s: float = 0.01) -> bool:
    """True if ``condition()`` holds at every poll for ``duration_s``, False as soon as it does not.

    For what must *not* happen ("no twist arrives"): the whole duration is the test, so it always waits it out
    when the condition holds.
    """
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        if not condition():
            return False
        time.sleep(poll_s)
    return condition()
