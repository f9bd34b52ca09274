"""``laif viewpoint --config FILE``: the active-perception service."""

from __future__ import annotations

import argparse

from laif.common.service import add_service_arguments as add_arguments
from laif.common.service import service_main
from laif.services.viewpoint.service import ViewpointService

__all__ = ["add_arguments", "main"]


def main(args: argparse.Namespace) -> int:
    return service_main(ViewpointService, args)
