"""``laif viz --config FILE``: the live 3-D view (a Foxglove WebSocket server)."""

from __future__ import annotations

import argparse

from laif.common.service import add_service_arguments as add_arguments
from laif.common.service import service_main
from laif.viz.service import VizService

__all__ = ["add_arguments", "main"]


def main(args: argparse.Namespace) -> int:
    return service_main(VizService, args)
