"""The skeleton every LAIF service runs in.

A service is one process: settings from a TOML file plus environment
overrides, logging, a Zenoh session, a liveliness token, a status queryable
(counters, settings, service details), and a clean shutdown on SIGINT and
SIGTERM that undeclares everything. A service class only declares what it
needs in :meth:`Service.start` and does its work in :meth:`Service.run`.

Readiness: the liveliness token ``laif/<cell>/alive/<service>`` means *ready*,
i.e. the service can do its job now, not merely that its process runs. A
service whose ``ready_on_start`` is true is ready once :meth:`Service.start`
has returned; any other calls :meth:`Service.mark_ready` itself when it is
(the robot bridge after its loop's first cycles and state, perception after
its first frame...). Until then its status says ``state = "starting"``, so
whoever waits for a service (``laif launch``, the demo, the benchmarks) waits
for the token, never for the process.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar, Generic, TypeVar

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict
from pydantic_settings import SettingsError as SourceError

import laif
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, open_session
from laif.common.errors import SettingsError
from laif.common.messages import ServiceStatus
from laif.common.settings_loading import check_environment, env_name_of, environment_parse_error, read_settings_file

S = TypeVar("S", bound="ServiceSettings")


class ServiceSettings(BaseSettings):
    """Settings shared by every service.

    Values come from (highest priority first) environment variables
    ``LAIF_<SERVICE>__<FIELD>`` (nested fields joined by ``__``, e.g.
    ``LAIF_FUSION__ZENOH__MODE=peer``), then the TOML file, then the defaults.
    """

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__", validate_default=True)

    cell: str = Field(default="default", pattern=r"^[A-Za-z0-9_.\-]+$", description="Work-cell key chunk.")
    log_level: str = Field(default="INFO", pattern=r"^(DEBUG|INFO|WARNING|ERROR)$")
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # The TOML file arrives as init values; the environment overrides it.
        return (env_settings, init_settings)


def env_prefix(service_name: str) -> str:
    return "LAIF_" + service_name.upper().replace("-", "_") + "__"


def load_settings(model: type[S], service_name: str, path: Path | None = None) -> S:
    """Settings of ``service_name`` from an optional TOML file and the environment.

    Raises :class:`SettingsError` naming the setting, its value and where it came from: a settings file that
    is missing, a folder, unreadable, not UTF-8 or not TOML; a ``LAIF_<SERVICE>__...`` variable that names no
    setting (with the closest one) or holds invalid JSON for a structured setting; a bad value. The ``laif``
    command line reports it as a runtime (configuration) failure: exit status 1.
    """
    values: dict[str, Any] = read_settings_file(path) if path is not None else {}
    prefix = env_prefix(service_name)
    check_environment(model, service_name, prefix)
    bound = type(model.__name__, (model,), {"model_config": SettingsConfigDict(env_prefix=prefix)})
    try:
        return bound(**values)
    except SourceError as exc:
        raise environment_parse_error(exc, model, service_name, prefix) from None
    except ValidationError as exc:
        first = exc.errors(include_url=False)[0]
        setting = ".".join(str(part) for part in first["loc"])
        env_name = env_name_of(model, prefix, first["loc"])
        source = f"{path} or ${env_name}" if path else f"${env_name}"
        raise SettingsError(
            f"setting {service_name}.{setting} = {first.get('input')!r} ({source}): {first['msg']}"
        ) from None


def override_settings(settings: S, service_name: str, source: str, **values: Any) -> S:
    """A copy of ``settings`` with ``values`` (by field name) validated as a settings file's would be.

    For command-line options, which win over the file and the environment; ``source`` names the option in the
    :class:`SettingsError` a bad value raises, e.g. ``setting viz.cell = '*' (--cell): String should match ...``.
    """
    copy = settings.model_copy(deep=True)
    for name, value in values.items():
        try:
            # Validation of one assignment: the constraints of the field, without reading the environment again.
            type(copy).__pydantic_validator__.validate_assignment(copy, name, value)
        except ValidationError as exc:
            raise SettingsError(
                f"setting {service_name}.{name} = {value!r} ({source}): {exc.errors(include_url=False)[0]['msg']}"
            ) from None
    return copy


def configure_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )


class Service(ABC, Generic[S]):
    """A LAIF service. Subclasses set ``name`` and ``settings_model`` and implement :meth:`start`."""

    name: ClassVar[str]
    settings_model: ClassVar[type[ServiceSettings]]
    #: Ready as soon as :meth:`start` returns; a service that needs more calls :meth:`mark_ready` itself.
    ready_on_start: ClassVar[bool] = True

    def __init__(self, settings: S, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.logger = logging.getLogger(f"laif.{self.name}")
        self.started_at = time.monotonic()
        self.state = "starting"
        self.ready = threading.Event()
        self._ready_lock = threading.Lock()

    def mark_ready(self) -> None:
        """Declare the liveliness token: the service can do its job now (any thread; only the first call counts)."""
        with self._ready_lock:
            if self.ready.is_set() or self.state != "starting":
                return
            self.bus.liveliness_token(keys.ALIVE.key(self.settings.cell, service=self.name))
            self.state = "running"
            self.ready.set()
        self.logger.info("ready after %.2f s", time.monotonic() - self.started_at)

    def mark_stopping(self) -> None:
        """From now on the service is stopping: a late :meth:`mark_ready` declares nothing."""
        with self._ready_lock:
            self.state = "stopping"

    @abstractmethod
    def start(self) -> None:
        """Declare publishers, subscribers and queryables on ``self.bus``."""

    def run(self, stop: threading.Event) -> None:
        """The service's main loop; the default just serves callbacks until asked to stop."""
        stop.wait()

    def shutdown(self) -> None:
        """Last actions before the declarations go (e.g. command the robot to rest)."""

    def status_details(self) -> dict[str, Any]:
        """Service-specific figures for the status queryable."""
        return {}

    def status(self) -> ServiceStatus:
        return ServiceStatus(
            stamp_ns=time.time_ns(),
            service=self.name,
            version=laif.__version__,
            state=self.state,
            uptime_s=time.monotonic() - self.started_at,
            counters=self.bus.counters.snapshot(),
            settings=self.settings.model_dump(mode="json"),
            details=self.status_details(),
        )


def install_stop_signals(stop: threading.Event) -> Callable[[], None]:
    """Set ``stop`` on SIGINT/SIGTERM; returns a function restoring the previous handlers."""

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        logging.getLogger("laif").info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    return lambda: [signal.signal(sig, handler) for sig, handler in previous.items()]  # type: ignore[func-returns-value]


def run_service(service_cls: type[Service[S]], settings: S, stop: threading.Event | None = None) -> int:
    """Run a service until ``stop`` is set (or SIGINT/SIGTERM when run in the main thread).

    Returns the process exit code: 0 after a clean stop.
    """
    stop = stop or threading.Event()
    restore = install_stop_signals(stop) if threading.current_thread() is threading.main_thread() else None
    logger = logging.getLogger(f"laif.{service_cls.name}")
    try:
        with open_session(settings.zenoh) as session, Bus(session, settings.cell, logger) as bus:
            service = service_cls(settings, bus)
            try:
                service.start()
                bus.queryable(
                    keys.STATUS.key(settings.cell, service=service.name), None, lambda _r, _p: service.status()
                )
                logger.info("started (pid %d, cell %s)", os.getpid(), settings.cell)
                if service.ready_on_start:
                    service.mark_ready()
                service.run(stop)
            except BaseException:
                # A failing shutdown must not replace the error that ended the service.
                service.mark_stopping()
                try:
                    service.shutdown()
                except Exception:
                    logger.exception("shutdown after a failure failed too")
                raise
            service.mark_stopping()
            service.shutdown()
        logger.info("stopped")
        return 0
    finally:
        if restore is not None:
            restore()


def add_service_arguments(parser: argparse.ArgumentParser) -> None:
    """The command-line arguments every service takes."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML settings file (environment variables LAIF_<SERVICE>__<FIELD> override it)",
    )


def service_main(service_cls: type[Service[Any]], args: argparse.Namespace) -> int:
    """Entry point of a service's ``laif <service>`` subcommand."""
    settings = load_settings(service_cls.settings_model, service_cls.name, args.config)
    configure_logging(settings.log_level)
    return run_service(service_cls, settings)
