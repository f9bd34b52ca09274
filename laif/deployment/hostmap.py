"""The host map: which services run on which host, how, and with which settings (loaded and validated).

A host map is a TOML file saying which services run on which host, how, and
with which settings (see ``deploy/sim.toml``; every key is optional unless
marked)::

    cell = "sim"                     # default liveliness keys laif/<cell>/alive/<service name>

    [router]                         # an in-process Zenoh router run by the launcher
    host = "robot-pc"                # on this host only (omit: on whichever host launches)
    listen = ["tcp/127.0.0.1:7447"]  # required

    [zenoh]                          # how the launcher itself connects (liveliness checks)
    connect = ["tcp/robot-pc:7447"]  # when it runs no router; ZenohSettings fields

    [defaults]                       # restart and stop policy; each service may override any of them
    restart = "on-failure"           # "no" | "on-failure" | "always"
    max_restarts = 5                 # consecutive restarts before giving up
    restart_delay_s = 1.0
    stable_after_s = 60.0            # a run this long resets the restart count
    startup_grace_s = 2.0            # exiting with an error sooner after the first start, before it
                                     # was seen alive, is a start failure
    fail_fast = true                 # a start failure stops the whole launch with an error
    stop_timeout_s = 5.0             # SIGTERM, then SIGKILL after this

    [env]                            # extra environment of every service
    OPENBLAS_NUM_THREADS = "1"

    [[service]]
    name = "robot_bridge"            # required, unique
    host = "robot-pc"                # default "localhost"
    command = ["laif", "robot-bridge"]   # or: module = "laif.services.robot_bridge.main"
    args = []                        # appended to the command
    config = "sim/robot_bridge.toml" # relative to the map file; passed as --config PATH
    config_flag = "--config"         # "" passes the path as a positional argument
    env = { LAIF_ROBOT_BRIDGE__CELL = "sim" }
    cwd = "."                        # relative to the map file; default: the launcher's directory
    alive = "laif/sim/alive/robot-bridge"  # liveliness key (default laif/<cell>/alive/<name>; the bridge's token is robot-bridge)
    enabled = true
    restart = "always"               # any [defaults] key

Commands: ``"laif"`` as the first word runs ``sys.executable -m laif`` and
``"python"``/``"python3"`` run ``sys.executable``, so the launcher's venv is
used without relying on ``PATH``; ``module = "x.y"`` runs
``sys.executable -m x.y`` (:func:`resolve_command`). The processes are run by
:class:`laif.deployment.supervisor.Launcher`.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from laif.common.bus import ZenohSettings
from laif.common.errors import SettingsError
from laif.common.messages import Name

RestartPolicy = Literal["no", "on-failure", "always"]
_HOST_PATTERN = r"^[A-Za-z0-9_.\-]+$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, coerce_numbers_to_str=True)


class Policy(_Strict):
    """Restart and stop policy of a service (``[defaults]``, overridable per service)."""

    restart: RestartPolicy = "on-failure"
    max_restarts: int = Field(default=5, ge=0)
    restart_delay_s: float = Field(default=1.0, ge=0.0, le=3600.0)
    stable_after_s: float = Field(default=60.0, gt=0.0)
    startup_grace_s: float = Field(default=2.0, ge=0.0)
    fail_fast: bool = True
    stop_timeout_s: float = Field(default=5.0, gt=0.0, le=600.0)


class RouterEntry(_Strict):
    """The in-process Zenoh router the launcher runs before the services."""

    host: str | None = Field(default=None, pattern=_HOST_PATTERN)
    listen: list[str] = Field(min_length=1)


class ServiceEntry(_Strict):
    """One service of the map: what to run, where, with which settings and policy."""

    name: Name
    host: str = Field(default="localhost", pattern=_HOST_PATTERN)
    enabled: bool = True
    command: list[str] | None = Field(default=None, min_length=1)
    module: str | None = Field(default=None, pattern=r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
    args: list[str] = Field(default_factory=list)
    config: Path | None = None
    config_flag: str = "--config"
    env: dict[str, str] = Field(default_factory=dict)
    cwd: Path | None = None
    alive: str | None = Field(default=None, min_length=1)
    # Policy overrides (None: the map's [defaults]).
    restart: RestartPolicy | None = None
    max_restarts: int | None = Field(default=None, ge=0)
    restart_delay_s: float | None = Field(default=None, ge=0.0, le=3600.0)
    stable_after_s: float | None = Field(default=None, gt=0.0)
    startup_grace_s: float | None = Field(default=None, ge=0.0)
    fail_fast: bool | None = None
    stop_timeout_s: float | None = Field(default=None, gt=0.0, le=600.0)

    @model_validator(mode="after")
    def _one_command(self) -> ServiceEntry:
        if (self.command is None) == (self.module is None):
            raise ValueError("give exactly one of command (a list of words) or module (a dotted module name)")
        if self.command is not None and not self.command[0]:
            raise ValueError("command[0] is empty")
        return self

    def policy(self, defaults: Policy) -> Policy:
        overrides = {name: getattr(self, name) for name in Policy.model_fields if getattr(self, name) is not None}
        return defaults.model_copy(update=overrides)


class HostMap(_Strict):
    """A whole host map (see the module docstring)."""

    cell: str | None = Field(default=None, pattern=_HOST_PATTERN)
    router: RouterEntry | None = None
    zenoh: ZenohSettings | None = None
    defaults: Policy = Field(default_factory=Policy)
    env: dict[str, str] = Field(default_factory=dict)
    service: list[ServiceEntry] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique_names(self) -> HostMap:
        seen: set[str] = set()
        for entry in self.service:
            if entry.name in seen:
                raise ValueError(f"service name {entry.name!r} appears more than once")
            seen.add(entry.name)
        return self

    def hosts(self) -> list[str]:
        hosts = {entry.host for entry in self.service}
        if self.router is not None and self.router.host is not None:
            hosts.add(self.router.host)
        return sorted(hosts)


def load_host_map(path: Path | str) -> HostMap:
    """Read and validate a host map, raising :class:`SettingsError` that names the bad entry."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SettingsError(f"host map {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SettingsError(f"host map {path} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"host map {path} is not valid TOML: {exc}") from None
    try:
        return HostMap.model_validate(raw)
    except ValidationError as exc:
        problems = [_describe(error, raw) for error in exc.errors(include_url=False)]
        raise SettingsError(f"host map {path}: " + "; ".join(problems)) from None


def _describe(error: Any, raw: dict[str, Any]) -> str:
    parts: list[str] = []
    location = list(error["loc"])
    for index, part in enumerate(location):
        if isinstance(part, int) and index > 0 and location[index - 1] == "service":
            entries = raw.get("service")
            name = entries[part].get("name") if isinstance(entries, list) and isinstance(entries[part], dict) else None
            parts[-1] += f"[{part}]" + (f" ({name!r})" if name is not None else "")
        else:
            parts.append(str(part))
    where = ".".join(parts) or "(top level)"
    message = error["msg"]
    if error["type"] in ("value_error", "missing"):
        return f"{where}: {message}"
    return f"{where} = {error.get('input')!r}: {message}"


def resolve_command(entry: ServiceEntry, map_dir: Path) -> list[str]:
    """The argv of a service: its command or module, its args and its config file."""
    if entry.module is not None:
        argv = [sys.executable, "-m", entry.module]
    else:
        assert entry.command is not None
        first, rest = entry.command[0], list(entry.command[1:])
        if first == "laif":
            argv = [sys.executable, "-m", "laif", *rest]
        elif first in ("python", "python3"):
            argv = [sys.executable, *rest]
        else:
            argv = [first, *rest]
    argv += entry.args
    if entry.config is not None:
        config = str(relative_to_map(entry.config, map_dir))
        argv += [entry.config_flag, config] if entry.config_flag else [config]
    return argv


def relative_to_map(path: Path, map_dir: Path) -> Path:
    """``path`` of a map entry, relative to the map's directory unless absolute."""
    return path if path.is_absolute() else (map_dir / path).resolve()
