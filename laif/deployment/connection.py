"""How a tool joins the lab's Zenoh network: ``--map``, ``--cell``, ``--connect`` and ``--zenoh-config``.

Every tool that connects (record, replay, operator, experiment, viz, bench suites
that take a live cell) takes the same options, parsed here only:

- ``--zenoh-config FILE``: a Zenoh JSON5 configuration, e.g. an identity's
  credential rendered by ``laif certs`` (TLS certificates, user and password,
  the router's endpoints). Its endpoints are used unless ``--connect`` is given.
- ``--connect ENDPOINT ...``: the router(s) to connect to.
- ``--map MAP``: a host map; its ``cell``, and its ``[zenoh]`` section (or
  its router's ``listen`` endpoints) when neither of the above is given.
- ``--cell CELL``: the work cell; default the map's.

Without any of them: the router on this machine (``tcp/127.0.0.1:7447``), or
a service's own Zenoh settings (``laif viz``). A tool that needs a cell and is
told none finds the one alive on the router (:func:`only_alive_cell`).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import zenoh as zenoh_api

from laif.client.operator import alive_cells
from laif.common.bus import ZenohSettings
from laif.common.errors import SettingsError
from laif.deployment.hostmap import load_host_map

LOCAL_ROUTER = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class Connection:
    """Where a tool connects: the Zenoh settings and the work cell (None when neither option nor map says)."""

    zenoh: ZenohSettings
    cell: str | None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The connection options of a tool (see the module docstring)."""
    group = parser.add_argument_group("connection")
    group.add_argument(
        "--map",
        type=Path,
        default=None,
        metavar="MAP",
        help="host map whose cell and router to use (e.g. deploy/lab.toml)",
    )
    group.add_argument("--cell", default=None, help="work cell (default: the host map's)")
    group.add_argument(
        "--connect",
        nargs="+",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh router(s) to connect to (default: the map's, else {LOCAL_ROUTER})",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config, e.g. the identity's credential from `laif certs` (TLS, user and "
        "password); its endpoints are used unless --connect is given",
    )


def resolve(args: argparse.Namespace, own: ZenohSettings | None = None) -> Connection:
    """The connection the options of :func:`add_arguments` ask for.

    ``own``: the Zenoh settings of a service started by hand (``laif viz``), kept as they are unless
    ``--map``, ``--connect`` or ``--zenoh-config`` says otherwise; a tool's own is the router on this machine.

    Raises
    ------
    SettingsError
        A host map or Zenoh config that does not exist or does not load (naming the file and the option).
    """
    host_map = None
    if args.map is not None:
        try:
            host_map = load_host_map(args.map)
        except SettingsError as exc:
            raise SettingsError(f"--map {args.map}: {exc}") from None
    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        raise SettingsError(f"--zenoh-config {args.zenoh_config}: no such file")
    given = host_map is not None or args.zenoh_config is not None or args.connect is not None
    zenoh = own if own is not None else ZenohSettings()
    if host_map is not None and host_map.zenoh is not None:
        zenoh = host_map.zenoh.model_copy()
    elif host_map is not None and host_map.router is not None:
        zenoh = ZenohSettings(connect=list(host_map.router.listen))
    if args.zenoh_config is not None:
        zenoh = zenoh.model_copy(update={"config_file": args.zenoh_config, "connect": []})  # the file's endpoints
    if args.connect is not None:
        zenoh = zenoh.model_copy(update={"connect": list(args.connect)})
    if given:
        zenoh = zenoh.model_copy(update={"mode": "client"})
    cell = args.cell if args.cell is not None else (host_map.cell if host_map is not None else None)
    return Connection(zenoh, cell)


def only_alive_cell(session: zenoh_api.Session, what: str, choose: str = "choose one with --cell") -> str:
    """The one cell alive on the router ``session`` reaches: for a tool told no cell (no ``--cell``, no map).

    ``what`` is what the tool does with the cell ("record"), ``choose`` how to pick one of several; both are for
    the messages.

    Raises
    ------
    SettingsError
        No cell alive, or several (naming them).
    """
    cells = alive_cells(session)
    if len(cells) == 1:
        return cells[0]
    if not cells:
        raise SettingsError(
            f"no service is alive on the router, so there is no cell to {what}: pass --cell CELL (or --map MAP)"
        )
    raise SettingsError(f"the router has several cells alive ({', '.join(cells)}): {choose}")
