"""``python -m laif.bench.faults attacks|fuzz ARGS``: the hostile clients that the scenarios run on a host."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import zenoh

from laif.bench.faults.attacks import attacks
from laif.bench.faults.fuzz import fuzz


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m laif.bench.faults", description="helpers run on a lab host")
    parser.add_argument("command", choices=["attacks", "fuzz"])
    parser.add_argument("args", help="JSON object of the command's arguments")
    options = parser.parse_args(argv)
    args = json.loads(options.args)
    secrets = Path(args.pop("secrets"))
    if options.command == "attacks":
        answer: Any = attacks(secrets, **args)
    else:
        answer = fuzz(secrets, **args)
    print(json.dumps(answer))
    return 0


if __name__ == "__main__":
    zenoh.init_log_from_env_or("error")
    sys.exit(_main(sys.argv[1:]))
