"""``laif experiment --viz``: the live view as a child process of the run (the demo launches it from its host map)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import zenoh

from laif.common import keys
from laif.common.bus import ZenohSettings
from laif.common.errors import LaifError

DEFAULT_PORT = 8765


class VizLaunchError(LaifError):
    """``laif viz`` did not come up for a run (names the port and the log)."""


def _accepts(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.settimeout(0.2)
        return probe.connect_ex(("127.0.0.1", port)) == 0


def _alive(session: zenoh.Session, key: str) -> bool:
    try:
        return any(reply.ok is not None for reply in session.liveliness().get(key, timeout=0.5))
    except zenoh.ZError:
        return False


@contextlib.contextmanager
def viz_process(session: zenoh.Session, cell: str, zenoh_settings: ZenohSettings, port: int, log: IO[str],
                config: Path | None = None, host: str = "127.0.0.1", timeout_s: float = 30.0) -> Iterator[str]:
    """Run ``laif viz`` on ``cell`` until the block ends; yields the address to open in Foxglove.

    ``config`` is its settings file; the cell, the Zenoh connection
    (``zenoh_settings``), the host and the port given here override it. It is
    up when its liveliness token appears (seen through ``session``).
    """
    if _accepts(port):
        raise VizLaunchError(f"port {port} is already in use: choose another with --viz PORT")
    env = {"LAIF_VIZ__CELL": cell, "LAIF_VIZ__PORT": str(port), "LAIF_VIZ__HOST": host,
           "LAIF_VIZ__ZENOH": zenoh_settings.model_dump_json()}
    command = [sys.executable, "-m", "laif", "viz"] + (["--config", str(config)] if config is not None else [])
    process = subprocess.Popen(command, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout_s
        alive_key = keys.ALIVE.key(cell, service="viz")
        while not (_accepts(port) and _alive(session, alive_key)):
            if process.poll() is not None:
                raise VizLaunchError(f"laif viz exited with status {process.returncode} before serving on port "
                                     f"{port} (its log: {getattr(log, 'name', 'the run log')})")
            if time.monotonic() > deadline:
                raise VizLaunchError(f"laif viz did not serve on port {port} within {timeout_s:g} s")
            time.sleep(0.1)
        yield f"ws://{'localhost' if host in ('127.0.0.1', '0.0.0.0') else host}:{port}"
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
