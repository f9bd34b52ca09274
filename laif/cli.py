"""The ``laif`` command line: one subcommand per service and tool.

Subcommand modules are imported only when chosen, so ``laif --help`` works on
a robot PC that has none of the perception stack installed.

Exit status: 0 success; 1 a runtime failure (a :class:`LaifError` a command
raises: a bad setting or settings file, a connection failure, a refused
command, a damaged recording, a failed check), reported as one line
``laif COMMAND: error: ...`` on stderr; 2 a usage error (unknown command,
bad arguments such as ``--reps 0``: argparse's usage message); 130 after
Ctrl-C; 141 when stdout was closed early (``laif schemas --json | head``):
the status a shell gives a program killed by SIGPIPE, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from laif import __version__
from laif.common.errors import LaifError

# name -> (module with add_arguments(parser) and main(args) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("laif.tools.router", "run a Zenoh router (the hub the services connect to)"),
    "schemas": ("laif.tools.schemas", "list every key expression with its message and JSON schema"),
    "fusion": ("laif.services.fusion.main", "the fusion service: repetitions, fusion, DMP training, model store"),
    "viewpoint": ("laif.services.viewpoint.main", "the viewpoint service: camera twist that descends det P"),
    "viz": ("laif.viz.main", "the live 3-D view: a Foxglove WebSocket server showing the cell over Zenoh"),
    "demo": ("laif.tools.demo", "the paper's two experiments through the real services over Zenoh (simulated)"),
    "simulate": ("laif.tools.simulate", "run the whole method offline on a simulated scene (no Zenoh)"),
    "bench": ("laif.bench.cli", "run a benchmark suite and print its numbers"),
    "record": ("laif.tools.record", "record the pipeline's Zenoh traffic to MCAP; `record info FILE` summarises one"),
    "replay": ("laif.recording.replay", "republish a recording on Zenoh with its recorded timing (or faster)"),
    "fuse": ("laif.recording.fuse", "re-run fusion and DMP training offline on a recording into a model store"),
    "launch": ("laif.tools.launch", "start a host's services from a host map, restart crashed ones, stop all cleanly"),
    "perception": ("laif.services.perception.main", "the perception service: camera frames -> fingertip observations"),
    "robot-bridge": (
        "laif.services.robot_bridge.main",
        "run the robot bridge (2 ms UR5e velocity loop); "
        "`robot-bridge calibration` reads the UR5e's factory calibration",
    ),
    "experiment": (
        "laif.tools.experiment",
        "run the repetitions of a skill on a cell (any host map), as the demo does",
    ),
    "operator": (
        "laif.tools.operator",
        "the operator's console of a cell: status, move-to, start, stop, abort, stop-robot, resume, jog",
    ),
    "certs": ("laif.tools.certs", "generate a test CA, TLS certificates, Zenoh passwords and configs for a lab"),
    "calibrate": ("laif.tools.calibrate", "camera intrinsics and hand-eye calibration with a ChArUco board"),
}

#: Commands renamed, kept under their old name for one release: old name -> new name. Run by the old name, a
#: command says once on stderr that the name is deprecated (``laif refuse`` read as "refuse", i.e. reject).
RENAMED: dict[str, str] = {
    "refuse": "fuse",
}


#: Exit status of a runtime failure (a LaifError) and of a usage error (argparse's own code).
EXIT_FAILURE = 1
EXIT_USAGE = 2
#: Exit status when stdout is closed before the output is written (128 + SIGPIPE, as a shell reports it).
EXIT_BROKEN_PIPE = 141


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="laif", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"laif {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_module, summary) in COMMANDS.items():
        sub.add_parser(name, help=summary, description=summary, add_help=False)
    for old, new in RENAMED.items():
        summary = f"deprecated: renamed to `laif {new}` (this name goes in the next release)"
        sub.add_parser(old, help=summary, description=summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in RENAMED:
        print(
            f"laif {argv[0]}: deprecated: the command is renamed to laif {RENAMED[argv[0]]} (the old name goes in "
            "the next release)",
            file=sys.stderr,
        )
        argv[0] = RENAMED[argv[0]]
    if not argv or argv[0] not in COMMANDS:
        build_parser().parse_args(argv)  # prints help or the usage error, and exits
        return EXIT_USAGE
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
        code = int(module.main(command_args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's shutdown
        return code
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except LaifError as exc:
        print(f"laif {name}: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that Python's final flush of the closed pipe raises nothing."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # stdout replaced (tests) or already closed
        pass


if __name__ == "__main__":
    sys.exit(main())
