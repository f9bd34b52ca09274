"""The unit tier's rule, enforced: a unit test starts no process and opens no Zenoh session (so no router).

While a test of tests/unit is set up, run and torn down, ``zenoh.open``, ``subprocess.Popen`` (and so
``subprocess.run``), ``os.fork`` and the interpreter's process spawner (``_posixsubprocess.fork_exec``, which
multiprocessing uses too) raise :class:`TierViolation`: such a test belongs in tests/integration (a service
against an in-process router) or tests/system (launched processes). Threads, files and sockets stay allowed.
"""

from __future__ import annotations

import _posixsubprocess
import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import zenoh


class TierViolation(AssertionError):
    """A unit test did what only the integration or the system tier may do."""


def _refusal(what: str) -> Any:
    def refuse(*_args: Any, **_kwargs: Any) -> Any:
        raise TierViolation(
            f"a unit test may not {what}: move it to tests/integration (a Zenoh router) or "
            "tests/system (launched processes)"
        )

    return refuse


class _RefusedPopen(subprocess.Popen):  # type: ignore[type-arg]
    """``subprocess.Popen`` that refuses to start (a subclass, so annotations and isinstance keep working)."""

    def __init__(self, *_args: Any, **_kwargs: Any) -> None:
        _refusal("start a process (subprocess)")()


@contextmanager
def unit_rule() -> Iterator[None]:
    """The unit tier's rule in force: no Zenoh session, no process."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(zenoh, "open", _refusal("open a Zenoh session"))
        patch.setattr(subprocess, "Popen", _RefusedPopen)
        patch.setattr(os, "fork", _refusal("fork a process"))
        patch.setattr(_posixsubprocess, "fork_exec", _refusal("start a process"))
        yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Iterator[None]:
    with unit_rule():
        yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Iterator[None]:
    with unit_rule():
        yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item: pytest.Item) -> Iterator[None]:
    with unit_rule():
        yield
