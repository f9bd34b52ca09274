"""``laif launch``: run one host's services from a host map, restart crashed ones, stop all cleanly.

The host map's format is in :mod:`laif.deployment.hostmap`, how the services are
run, restarted and stopped in :mod:`laif.deployment.supervisor`.
"""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path

from laif.common.service import configure_logging, install_stop_signals
from laif.deployment.supervisor import Launcher

LOGGER = logging.getLogger("laif.launch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", type=Path, help="host map (TOML), e.g. deploy/sim.toml")
    parser.add_argument(
        "--host", default=None, help="run only this host's services (and its router); default: everything in the map"
    )
    parser.add_argument(
        "--service", action="append", default=None, metavar="NAME", help="run only this service (repeatable)"
    )
    parser.add_argument("--dry-run", action="store_true", help="validate the map, print what would run, and exit")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])


def main(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    launcher = Launcher(args.map, host=args.host, services=args.service)
    if args.dry_run:
        print("\n".join(launcher.plan()))
        return 0
    stop = threading.Event()
    restore = install_stop_signals(stop)
    try:
        launcher.start()
        return launcher.run(stop)
    finally:
        launcher.stop()
        restore()
        LOGGER.info("stopped")
