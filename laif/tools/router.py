"""``laif router``: a Zenoh router in this process until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import threading

from laif.common.bus import router
from laif.common.service import configure_logging, install_stop_signals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", default=None,
                        help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447")
    parser.add_argument("--log-level", default="INFO")


def main(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    listen = args.listen or ["tcp/127.0.0.1:7447"]
    stop = threading.Event()
    restore = install_stop_signals(stop)
    try:
        with router(listen):
            logging.getLogger("laif.router").info("listening on %s", ", ".join(listen))
            stop.wait()
    finally:
        restore()
    return 0
