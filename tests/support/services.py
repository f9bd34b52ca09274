"""Services under test: run in a thread of the test process, or as a process of their own."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from laif.common.service import Service, ServiceSettings, run_service


class ServiceThread:
    """A service run by :func:`run_service` in a thread of the test process, as its command would run it.

    A context manager: leaving it stops the service (as SIGTERM would) and waits for it.
    """

    def __init__(self, service_cls: type[Service[Any]], settings: ServiceSettings) -> None:
        self._stop = threading.Event()
        self._codes: list[int] = []
        self._thread = threading.Thread(
            target=lambda: self._codes.append(run_service(service_cls, settings, self._stop))
        )
        self._thread.start()

    def __enter__(self) -> ServiceThread:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    @property
    def exit_code(self) -> int | None:
        """What :func:`run_service` returned, or None while it runs."""
        return self._codes[0] if self._codes else None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Stop the service; its exit code, or None if it still runs after ``timeout_s``."""
        self._stop.set()
        self._thread.join(timeout=timeout_s)
        return self.exit_code


@contextmanager
def laif_process(*args: str, **popen: Any) -> Iterator[subprocess.Popen[Any]]:
    """``python -m laif ARGS`` (a service, the recorder, the launcher) as a process; killed if still running.

    ``popen`` goes to :class:`subprocess.Popen` (``stderr``, ``env``, ...).
    """
    with script_process("-m", "laif", *args, **popen) as process:
        yield process


@contextmanager
def script_process(*args: str, **popen: Any) -> Iterator[subprocess.Popen[Any]]:
    """``python ARGS`` as a process; killed at the end if the test did not stop it."""
    process = subprocess.Popen([sys.executable, *args], **popen)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()
