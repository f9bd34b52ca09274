"""The process supervisor of ``laif launch``: one host's services of a host map run, restarted, stopped.

Every service runs in its own process group with its output prefixed by
``[name]`` on the launcher's stderr (the host map's format:
:mod:`laif.deployment.hostmap`).

``--host NAME`` starts the services whose ``host`` is ``NAME`` (and the router
if it is on ``NAME`` or has no host); without it, everything in the map runs
here. SIGINT/SIGTERM stop every service (SIGTERM to its process group, SIGKILL
after ``stop_timeout_s``), then the router; the exit code is 0 after such a
stop. A service that fails to start (cannot be executed, or exits with an error
code within ``startup_grace_s`` of its first start, before it was seen alive)
is an error naming it and showing its last output; with ``fail_fast`` the
launch stops (exit code 1). A service killed by a signal is a crash (restart
policy), not a start failure.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Literal

import zenoh

from laif.common import keys
from laif.common.bus import ZenohSettings, open_session, router
from laif.common.errors import LaifError, SettingsError
from laif.deployment.hostmap import Policy, ServiceEntry, load_host_map, relative_to_map, resolve_command

LOGGER = logging.getLogger("laif.launch")

State = Literal["pending", "running", "restarting", "exited", "failed", "stopped"]
_OUTPUT_LINES = 40
_POLL_S = 0.05


class LaunchError(LaifError):
    """A service that cannot be started, stays down, or is not alive in time (naming the service)."""


@dataclass(frozen=True)
class ProcessStatus:
    """A snapshot of one managed service."""

    name: str
    state: State
    pid: int | None
    starts: int
    restarts: int
    returncode: int | None
    uptime_s: float
    command: list[str]
    error: str | None
    last_output: list[str]


@dataclass
class _Managed:
    entry: ServiceEntry
    policy: Policy
    argv: list[str]
    env: dict[str, str]
    cwd: Path | None
    alive_key: str | None
    state: State = "pending"
    popen: subprocess.Popen[str] | None = None
    starts: int = 0
    restarts: int = 0
    started_at: float = 0.0
    next_start_at: float = 0.0
    returncode: int | None = None
    error: str | None = None
    seen_alive: bool = False
    output: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=_OUTPUT_LINES))
    reader: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self.entry.name


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class Launcher:
    """Runs the services of one host of a host map (see the module docstring).

    Use as a context manager (``start`` on entry, ``stop`` on exit)::

        with Launcher(Path("deploy/sim.toml")) as launcher:
            launcher.wait_until_alive(timeout_s=20)
            ...

    Parameters
    ----------
    map_path : the host map (TOML).
    host : run the services of this host; ``None`` runs every service of the map.
    services : run only these services of the selection (``None``: all enabled ones).
    output : where the services' output lines go, prefixed by ``[name]``
        (``None``: the launcher's ``sys.stderr``).

    Raises
    ------
    SettingsError
        A bad map, a host or service that is not in it, a missing config file.
    """

    def __init__(
        self,
        map_path: Path | str,
        host: str | None = None,
        services: list[str] | None = None,
        output: IO[str] | None = None,
    ) -> None:
        self.map_path = Path(map_path).resolve()
        self.map = load_host_map(self.map_path)
        self.host = host
        self._output = output
        self._output_lock = threading.Lock()
        map_dir = self.map_path.parent
        if host is not None and host not in self.map.hosts():
            raise SettingsError(
                f"host map {self.map_path}: no service or router for host {host!r}; "
                f"hosts in the map: {', '.join(self.map.hosts()) or 'none'}"
            )
        selected = [e for e in self.map.service if host is None or e.host == host]
        if services is not None:
            known = {e.name for e in selected}
            unknown = [name for name in services if name not in known]
            if unknown:
                raise SettingsError(
                    f"host map {self.map_path}: no service {', '.join(map(repr, unknown))}"
                    f"{'' if host is None else f' on host {host!r}'}; "
                    f"services: {', '.join(sorted(known)) or 'none'}"
                )
            selected = [e for e in selected if e.name in services]
        else:
            selected = [e for e in selected if e.enabled]
        self._managed: list[_Managed] = []
        for entry in selected:
            if entry.config is not None and not relative_to_map(entry.config, map_dir).is_file():
                raise SettingsError(
                    f"host map {self.map_path}: service {entry.name!r}: config file "
                    f"{relative_to_map(entry.config, map_dir)} does not exist"
                )
            cwd = relative_to_map(entry.cwd, map_dir) if entry.cwd is not None else None
            if cwd is not None and not cwd.is_dir():
                raise SettingsError(f"host map {self.map_path}: service {entry.name!r}: cwd {cwd} is not a directory")
            env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.map.env, **entry.env}
            alive_key = entry.alive
            if alive_key is None and self.map.cell is not None:
                alive_key = keys.ALIVE.key(self.map.cell, service=entry.name)
            self._managed.append(
                _Managed(entry, entry.policy(self.map.defaults), resolve_command(entry, map_dir), env, cwd, alive_key)
            )
        router_entry = self.map.router
        self.runs_router = router_entry is not None and (host is None or router_entry.host in (None, host))
        if not self._managed and not self.runs_router:
            raise SettingsError(
                f"host map {self.map_path}: nothing to run{'' if host is None else f' on host {host!r}'}"
            )
        self._lock = threading.RLock()
        self._stack = contextlib.ExitStack()
        self._session: zenoh.Session | None = None
        self._watch_session_failed = False
        self._monitor: threading.Thread | None = None
        self._stopping = threading.Event()
        self._started = False
        self._failure: LaunchError | None = None

    # -- lifecycle ---------------------------------------------------------------------------------

    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Start the router (when this host runs it), then every selected service; returns at once.

        Raises
        ------
        SettingsError
            The router cannot listen on its endpoints.
        LaunchError
            A service's command cannot be executed (and ``fail_fast``).
        """
        with self._lock:
            if self._started:
                raise LaunchError("the launcher is already started")
            self._started = True
        try:
            if self.runs_router:
                assert self.map.router is not None
                self._session = self._stack.enter_context(router(self.map.router.listen))
                LOGGER.info("router listening on %s", ", ".join(self.map.router.listen))
            with self._lock:
                for managed in self._managed:
                    self._spawn(managed)
                if self._failure is not None:
                    raise self._failure
        except BaseException:
            self.stop()
            raise
        self._monitor = threading.Thread(target=self._watch, name="laif-launch-monitor", daemon=True)
        self._monitor.start()

    def stop(self) -> None:
        """Stop every service (SIGTERM, SIGKILL after its ``stop_timeout_s``), then the router. Idempotent."""
        self._stopping.set()
        if self._monitor is not None and self._monitor is not threading.current_thread():
            self._monitor.join(timeout=5.0)
        with self._lock:
            running = [m for m in self._managed if m.popen is not None and m.popen.poll() is None]
            for managed in running:
                LOGGER.info("stopping %s (pid %d)", managed.name, managed.popen.pid)  # type: ignore[union-attr]
                self._signal_group(managed, signal.SIGTERM)
            now = time.monotonic()
            for managed in running:
                assert managed.popen is not None
                try:
                    managed.popen.wait(timeout=max(0.0, now + managed.policy.stop_timeout_s - time.monotonic()))
                except subprocess.TimeoutExpired:
                    LOGGER.warning(
                        "%s did not stop within %.1f s of SIGTERM: sending SIGKILL",
                        managed.name,
                        managed.policy.stop_timeout_s,
                    )
                    self._signal_group(managed, signal.SIGKILL)
                    managed.popen.wait()
                managed.returncode = managed.popen.returncode
                self._kill_leftovers(managed)
            for managed in self._managed:
                if managed.state in ("running", "restarting"):
                    managed.state = "stopped"
                if managed.reader is not None:
                    managed.reader.join(timeout=1.0)
        self._stack.close()
        self._session = None

    def run(self, stop: threading.Event) -> int:
        """Supervise until ``stop`` is set (returns 0) or every service has ended for good.

        Returns 0 when all ended cleanly, 1 when one failed. A router on this
        host keeps the launcher running until ``stop``.

        Raises
        ------
        LaunchError
            A service failed to start and its policy has ``fail_fast``.
        """
        while not stop.wait(_POLL_S):
            with self._lock:
                if self._failure is not None:
                    raise self._failure
                if not self.runs_router and all(m.state in ("exited", "failed") for m in self._managed):
                    failed = [m.name for m in self._managed if m.state == "failed"]
                    if failed:
                        LOGGER.error("every service has ended; failed: %s", ", ".join(failed))
                    return 1 if failed else 0
        return 0

    # -- status ------------------------------------------------------------------------------------

    @property
    def processes(self) -> dict[str, ProcessStatus]:
        """The status of every selected service, by name."""
        now = time.monotonic()
        with self._lock:
            return {
                m.name: ProcessStatus(
                    name=m.name,
                    state=m.state,
                    pid=m.popen.pid if m.popen is not None else None,
                    starts=m.starts,
                    restarts=m.restarts,
                    returncode=m.returncode,
                    uptime_s=now - m.started_at if m.state == "running" else 0.0,
                    command=list(m.argv),
                    error=m.error,
                    last_output=list(m.output),
                )
                for m in self._managed
            }

    @property
    def failure(self) -> LaunchError | None:
        """The start failure that stops the launch (``fail_fast``), if any."""
        with self._lock:
            return self._failure

    def is_alive(self, name: str) -> bool:
        """Whether service ``name`` is up.

        With a liveliness key (``alive``, or the map's ``cell``) and a Zenoh
        session (the launcher's router, or ``[zenoh]``): the process runs and
        holds its token. Otherwise: the process runs and has survived its
        ``startup_grace_s``.
        """
        with self._lock:
            managed = next((m for m in self._managed if m.name == name), None)
            if managed is None:
                raise LaunchError(f"no service {name!r} in this launch")
            if managed.state != "running" or managed.popen is None or managed.popen.poll() is not None:
                return False
            key = managed.alive_key
            survived_startup = time.monotonic() - managed.started_at >= managed.policy.startup_grace_s
        session = self._watch_session() if key is not None else None
        if session is None:
            alive = survived_startup
        else:
            alive = any(reply.ok is not None for reply in session.liveliness().get(key, timeout=0.5))
        if alive:
            with self._lock:
                managed.seen_alive = True
        return alive

    def wait_until_alive(self, timeout_s: float = 20.0) -> None:
        """Block until every selected service is alive (see :meth:`is_alive`).

        Raises
        ------
        LaunchError
            A service failed, or is not alive after ``timeout_s`` (naming it,
            its state and its last output).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if self._failure is not None:
                    raise self._failure
                failed = [m for m in self._managed if m.state in ("failed", "exited", "stopped")]
                if failed:
                    raise LaunchError("; ".join(m.error or self._explain(m, f"has {m.state}") for m in failed))
            waiting = [m for m in self._managed if not self.is_alive(m.name)]
            if not waiting:
                return
            if time.monotonic() >= deadline:
                with self._lock:
                    raise LaunchError(
                        "; ".join(
                            self._explain(
                                m,
                                f"is not alive after {timeout_s:.1f} s (state {m.state}"
                                + (f", no liveliness token on {m.alive_key})" if m.alive_key else ")"),
                            )
                            for m in waiting
                        )
                    )
            time.sleep(0.1)

    def plan(self) -> list[str]:
        """Human-readable lines of what :meth:`start` would run."""
        lines = []
        if self.runs_router:
            assert self.map.router is not None
            lines.append(f"router: listen on {', '.join(self.map.router.listen)}")
        for m in self._managed:
            policy = m.policy
            lines.append(
                f"{m.name} (host {m.entry.host}, restart {policy.restart}, max {policy.max_restarts}): "
                + shlex.join(m.argv)
            )
        return lines

    # -- internals ---------------------------------------------------------------------------------

    def _watch_session(self) -> zenoh.Session | None:
        if self._session is not None or self._watch_session_failed:
            return self._session
        with self._lock:
            if self._session is None and not self._watch_session_failed:
                try:
                    self._session = self._stack.enter_context(open_session(self.map.zenoh or ZenohSettings()))
                except SettingsError as exc:
                    LOGGER.warning("cannot watch liveliness, checking processes only: %s", exc)
                    self._watch_session_failed = True
        return self._session

    def _spawn(self, managed: _Managed) -> None:
        """Start ``managed`` (the lock is held)."""
        managed.starts += 1
        managed.returncode = None
        try:
            popen = subprocess.Popen(
                managed.argv,
                cwd=managed.cwd,
                env=managed.env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                text=True,
                errors="replace",
                bufsize=1,
            )
        except OSError as exc:
            managed.state = "failed"
            managed.popen = None
            managed.error = f"service {managed.name!r} cannot be started: {exc} (command: {shlex.join(managed.argv)})"
            LOGGER.error("%s", managed.error)
            if managed.policy.fail_fast and self._failure is None:
                self._failure = LaunchError(managed.error)
            return
        managed.popen = popen
        managed.state = "running"
        managed.started_at = time.monotonic()
        managed.reader = threading.Thread(
            target=self._relay, args=(managed, popen), daemon=True, name=f"laif-launch-{managed.name}"
        )
        managed.reader.start()
        LOGGER.info("started %s (pid %d): %s", managed.name, popen.pid, shlex.join(managed.argv))

    def _relay(self, managed: _Managed, popen: subprocess.Popen[str]) -> None:
        assert popen.stdout is not None
        with popen.stdout:
            for line in popen.stdout:
                line = line.rstrip("\n")
                managed.output.append(line)
                with self._output_lock:
                    sink = self._output or sys.stderr
                    try:
                        sink.write(f"[{managed.name}] {line}\n")
                        sink.flush()
                    except (OSError, ValueError):
                        pass

    def _watch(self) -> None:
        while not self._stopping.wait(_POLL_S):
            with self._lock:
                if self._stopping.is_set():
                    return
                now = time.monotonic()
                for managed in self._managed:
                    if managed.state == "running" and managed.popen is not None and managed.popen.poll() is not None:
                        self._exited(managed, now)
                    if managed.state == "restarting" and now >= managed.next_start_at:
                        self._spawn(managed)

    def _exited(self, managed: _Managed, now: float) -> None:
        """React to the exit of ``managed`` per its policy (the lock is held)."""
        assert managed.popen is not None
        self._kill_leftovers(managed)
        if managed.reader is not None:
            managed.reader.join(timeout=0.5)  # collect its last words for the error message
        code = managed.popen.returncode
        managed.returncode = code
        ran_for = now - managed.started_at
        policy = managed.policy
        if ran_for >= policy.stable_after_s:
            managed.restarts = 0
        what = f"service {managed.name!r} (pid {managed.popen.pid}) {_describe_exit(code)} after {ran_for:.1f} s"
        if code > 0 and managed.starts == 1 and not managed.seen_alive and ran_for < policy.startup_grace_s:
            managed.error = self._explain(
                managed,
                f"failed to start: it {_describe_exit(code)} {ran_for:.1f} s "
                f"after starting (command: {shlex.join(managed.argv)})",
            )
            if policy.fail_fast:
                managed.state = "failed"
                LOGGER.error("%s", managed.error)
                if self._failure is None:
                    self._failure = LaunchError(managed.error)
                return
        restart = policy.restart == "always" or (policy.restart == "on-failure" and code != 0)
        if not restart:
            managed.state = "exited" if code == 0 else "failed"
            if code != 0:
                managed.error = what
                LOGGER.error("%s; restart policy %r: not restarting", what, policy.restart)
            else:
                LOGGER.info("%s", what)
            return
        if managed.restarts >= policy.max_restarts:
            managed.state = "exited" if code == 0 else "failed"
            managed.error = f"{what}; restart limit reached ({policy.max_restarts} restarts)"
            LOGGER.error("%s", managed.error)
            return
        managed.restarts += 1
        managed.state = "restarting"
        managed.next_start_at = now + policy.restart_delay_s
        LOGGER.warning(
            "%s; restarting in %.1f s (restart %d of at most %d)",
            what,
            policy.restart_delay_s,
            managed.restarts,
            policy.max_restarts,
        )

    def _explain(self, managed: _Managed, what: str) -> str:
        """``service 'name' <what>`` followed by the service's last output lines."""
        text = f"service {managed.name!r} {what}"
        if managed.output:
            text += "; last output:\n    " + "\n    ".join(list(managed.output)[-10:])
        return text

    def _signal_group(self, managed: _Managed, sig: signal.Signals) -> bool:
        """Send ``sig`` to the service's process group; whether any process got it."""
        assert managed.popen is not None
        try:
            os.killpg(managed.popen.pid, sig)
        except ProcessLookupError:
            return False
        except PermissionError:
            managed.popen.send_signal(sig)
        return True

    def _kill_leftovers(self, managed: _Managed) -> None:
        """SIGKILL what remains of the process group of a service whose main process has ended.

        (The group id stays reserved while any member lives, so this reaches
        only the service's own descendants.)
        """
        if self._signal_group(managed, signal.SIGKILL):
            LOGGER.warning(
                "killed processes left behind by %s (process group %d)",
                managed.name,
                managed.popen.pid if managed.popen is not None else -1,
            )
