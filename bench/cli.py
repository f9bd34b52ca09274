"""``laif bench <suite> [--json]``: measured numbers of one benchmark suite as one JSON object."""

from __future__ import annotations

import argparse
import importlib
import json

# suite -> module exposing run(quick: bool) -> dict of measured numbers
SUITES: dict[str, str] = {
    "messages": "laif.bench.messages",
    "perception": "laif.bench.perception",
    "robot": "laif.bench.robot",
    "core": "laif.bench.core",
    "recording": "laif.bench.recording",
    "pipeline": "laif.bench.pipeline",
    "load": "laif.bench.load",
    "faults": "laif.bench.faults.report",
    "hardening": "laif.bench.hardening",
    "cold-starts": "laif.bench.cold_starts",
    "alignment": "laif.bench.alignment",
    "gradients": "laif.bench.gradients",
    "demonstrators": "laif.bench.demonstrators",
    "viz": "laif.bench.viz",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("suite", choices=sorted(SUITES), help="benchmark suite")
    parser.add_argument("--json", action="store_true", help="print only the JSON object")
    parser.add_argument("--quick", action="store_true", help="short run (smoke test; numbers less stable)")


def main(args: argparse.Namespace) -> int:
    results = importlib.import_module(SUITES[args.suite]).run(quick=args.quick)
    if args.json:
        print(json.dumps(results))
    else:
        print(json.dumps(results, indent=2))
    return 0
