"""``laif viz [--config FILE] [--map MAP] [--cell CELL] [--connect ENDPOINT ...] [--zenoh-config FILE]``: the live
3-D view (a Foxglove WebSocket server).

The connection options are :mod:`laif.deployment.connection`'s, as for every tool, and win over the settings file
and the ``LAIF_VIZ__...`` environment. The cell is ``--cell``, else the map's, else the settings' ``cell``
(file or ``LAIF_VIZ__CELL``), else the one cell alive on the router (an error naming them when it is not one);
the Zenoh connection is the options', else the settings' ``[zenoh]``.
"""

from __future__ import annotations

import argparse
import logging

from laif.common.bus import open_session
from laif.common.service import (
    add_service_arguments,
    configure_logging,
    load_settings,
    override_settings,
    run_service,
)
from laif.deployment import connection
from laif.viz.service import VizService, VizSettings

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    connection.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    settings = load_settings(VizSettings, VizService.name, args.config)
    configure_logging(settings.log_level)
    joined = connection.resolve(args, own=settings.zenoh)
    cell = joined.cell if joined.cell is not None else (settings.cell if "cell" in settings.model_fields_set else None)
    if cell is None:
        with open_session(joined.zenoh) as session:
            cell = connection.only_alive_cell(session, "show")
        logging.getLogger("laif.viz").info("showing cell %s (the only one alive on the router)", cell)
    # Only --cell can be invalid here: a map's cell, the settings' and the router's are key chunks already.
    return run_service(
        VizService, override_settings(settings, VizService.name, "--cell", cell=cell, zenoh=joined.zenoh)
    )
