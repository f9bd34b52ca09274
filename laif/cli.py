"""The ``laif`` command line: one subcommand per service and tool.

Subcommand modules are imported only when chosen, so ``laif --help`` works on
a robot PC that has none of the perception stack installed.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from laif.common.errors import LaifError

# name -> (module with add_arguments(parser) and main(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("laif.tools.router", "run a Zenoh router (the hub the services connect to)"),
    "schemas": ("laif.tools.schemas", "list every key expression with its message and JSON schema"),
    "fusion": ("laif.services.fusion.main", "the fusion service: repetitions, fusion, DMP training, model store"),
    "viewpoint": ("laif.services.viewpoint.main", "the viewpoint service: camera twist that descends det P"),
    "simulate": ("laif.tools.simulate", "run the whole method offline on a simulated scene (no Zenoh)"),
    "bench": ("laif.bench.cli", "run a benchmark suite and print its numbers"),
    "perception": ("laif.services.perception.main", "the perception service: camera frames -> fingertip observations"),
    "robot-bridge": ("laif.services.robot_bridge.main", "run the robot bridge (2 ms UR5e velocity loop)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="laif", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, summary) in COMMANDS.items():
        command = sub.add_parser(name, help=summary, description=summary)
        command.set_defaults(module=module)
        # Arguments are declared by the module itself, imported lazily below.
        command.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    module = importlib.import_module(args.module)
    command_parser = argparse.ArgumentParser(prog=f"laif {args.command}", description=COMMANDS[args.command][1])
    module.add_arguments(command_parser)
    command_args = command_parser.parse_args(args.args)
    try:
        return int(module.main(command_args) or 0)
    except LaifError as exc:
        print(f"laif {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
