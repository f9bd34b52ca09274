"""Shared fixtures: a real in-process Zenoh router on a free loopback port and clients of it."""

from __future__ import annotations

import os

# As the laif command does: single-threaded BLAS for LAIF's tiny matrices (before numpy is imported).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session, router

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def zenoh_endpoint() -> Iterator[str]:
    """The endpoint of a running in-process router (multicast off, loopback only)."""
    endpoint = free_loopback_endpoint()
    with router([endpoint]):
        yield endpoint


@pytest.fixture()
def client_settings(zenoh_endpoint: str) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=[zenoh_endpoint])


@pytest.fixture()
def open_bus(client_settings: ZenohSettings) -> Iterator[Callable[[], Bus]]:
    """Factory of buses on fresh client sessions; all closed at teardown."""
    with ExitStack() as stack:

        def make(cell: str = "test") -> Bus:
            session: zenoh.Session = stack.enter_context(open_session(client_settings))
            return stack.enter_context(Bus(session, cell))

        yield make


def shared_path(env: str, default: str) -> Path:
    """A folder of ../shared found through the environment (set by .ci/run), else the default."""
    return Path(os.environ.get(env, str(REPO.parent / "shared" / default)))
