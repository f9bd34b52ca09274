"""``laif fusion --config FILE``: the fusion and model-store service."""

from __future__ import annotations

import argparse

from laif.common.service import add_service_arguments as add_arguments
from laif.common.service import service_main
from laif.services.fusion.service import FusionService

__all__ = ["add_arguments", "main"]


def main(args: argparse.Namespace) -> int:
    return service_main(FusionService, args)
