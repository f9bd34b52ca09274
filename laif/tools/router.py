"""``laif router``: a Zenoh router in this process until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path

from laif.common.bus import ZenohSettings, open_session
from laif.common.service import configure_logging, install_stop_signals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        default=None,
        help="endpoint to listen on (repeatable); default tcp/127.0.0.1:7447, or the --config file's listen/endpoints",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="Zenoh JSON5 configuration applied first (TLS, authentication, access control; "
        "see deploy/lab/zenoh/router.json5)",
    )
    parser.add_argument(
        "--alive",
        default=None,
        metavar="KEY",
        help="declare a liveliness token on KEY while running (e.g. laif/lab1/alive/router)",
    )
    parser.add_argument("--log-level", default="INFO")


def main(args: argparse.Namespace) -> int:
    configure_logging(args.log_level)
    listen = args.listen or ([] if args.config is not None else ["tcp/127.0.0.1:7447"])
    settings = ZenohSettings(mode="router", connect=[], listen=listen, config_file=args.config)
    stop = threading.Event()
    restore = install_stop_signals(stop)
    try:
        with open_session(settings) as session:
            token = session.liveliness().declare_token(args.alive) if args.alive else None
            logging.getLogger("laif.router").info(
                "listening on %s", ", ".join(listen) if listen else "the endpoints of " + str(args.config)
            )
            stop.wait()
            if token is not None:
                token.undeclare()
    finally:
        restore()
    return 0
