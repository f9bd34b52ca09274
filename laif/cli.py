"""The ``laif`` command line: one subcommand per service and tool.

Subcommand modules are imported only when chosen, so ``laif --help`` works on
a robot PC that has none of the perception stack installed.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from laif.common.errors import LaifError

# name -> (module with add_arguments(parser) and main(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("laif.tools.router", "run a Zenoh router (the hub the services connect to)"),
    "schemas": ("laif.tools.schemas", "list every key expression with its message and JSON schema"),
    "fusion": ("laif.services.fusion.main", "the fusion service: repetitions, fusion, DMP training, model store"),
    "viewpoint": ("laif.services.viewpoint.main", "the viewpoint service: camera twist that descends det P"),
    "demo": ("laif.tools.demo", "the paper's two experiments through the real services over Zenoh (simulated)"),
    "simulate": ("laif.tools.simulate", "run the whole method offline on a simulated scene (no Zenoh)"),
    "bench": ("laif.bench.cli", "run a benchmark suite and print its numbers"),
    "record": ("laif.tools.record", "record the pipeline's Zenoh traffic to MCAP; `record info FILE` summarises one"),
    "replay": ("laif.recording.replay", "republish a recording on Zenoh with its recorded timing (or faster)"),
    "refuse": ("laif.recording.refuse", "re-run fusion and DMP training offline on a recording into a model store"),
    "launch": ("laif.tools.launch", "start a host's services from a host map, restart crashed ones, stop all cleanly"),
    "perception": ("laif.services.perception.main", "the perception service: camera frames -> fingertip observations"),
    "robot-bridge": ("laif.services.robot_bridge.main", "run the robot bridge (2 ms UR5e velocity loop)"),
    "certs": ("laif.tools.certs", "generate a test CA, TLS certificates, Zenoh passwords and configs for a lab"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="laif", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_module, summary) in COMMANDS.items():
        sub.add_parser(name, help=summary, description=summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints help or the usage error, and exits
        return 2
    name, rest = argv[0], argv[1:]
    # LAIF's matrices are tiny: threaded BLAS only adds spinning threads that fight the 2 ms loops
    # (set before numpy is first imported; an explicit setting wins).
    for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(variable, "1")
    module = importlib.import_module(COMMANDS[name][0])
    # Each command declares its own arguments, in the module that is imported only when chosen.
    command_parser = argparse.ArgumentParser(prog=f"laif {name}", description=COMMANDS[name][1])
    module.add_arguments(command_parser)
    command_args = command_parser.parse_args(rest)
    try:
        return int(module.main(command_args) or 0)
    except LaifError as exc:
        print(f"laif {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
