"""``laif experiment``: run the repetitions of a skill on a cell, as the demo does on the simulated one.

    laif experiment --map deploy/lab.toml [--host NAME] [--skill NAME] --reps N [--out DIR] [--yes]
                    [--first-duration S] [--max-duration S] [--viz [PORT]] [--viz-config FILE]
                    [--connect ... | --zenoh-config FILE] [--cell CELL]

Per repetition: move the robot to the reference start configuration (cycled;
on a real robot after one confirmation, skipped with ``--yes``), wait until
the camera sees the hand, start, let the data end it (fusion's end
detection) or press Enter to stop it, wait for the trained model. Repetition
1 has no model to tell its end: Enter ends it (or ``--first-duration``).
``--host NAME`` also launches that host's services of the map for the run (as
``laif launch`` does); without it the cell's services must already run. The
table (det P, camera motion, the enough-repetitions cue; the errors too when
a simulated camera publishes the ground truth) goes to the terminal and to
the run folder (``--out``, default ``runs/experiment-<time>``; ``summary.json``),
then the figures (matplotlib, the ``plots`` extra: without it one line says so
and the results stay).
``--viz`` runs the live view (``laif viz``) on this machine for the run and
prints the address to open in Foxglove.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from laif.client.operator import FUSION, OperatorClient
from laif.common.bus import Bus, ZenohSettings, open_session
from laif.common.reference import REFERENCE_STARTS
from laif.demo.analysis import RepetitionLog, repetition_row, theorem1_fraction
from laif.demo.figures import PlotsUnavailable, save_figures
from laif.demo.run import Recorder, RepetitionPlan, run_repetition
from laif.deployment import connection
from laif.deployment.supervisor import Launcher
from laif.simulation.metrics import format_table
from laif.tools.arguments import port_number, positive_int
from laif.tools.operator import DEFAULT_CELL, ConsoleError, confirm_motion
from laif.viz.launch import DEFAULT_PORT, viz_host_map
from laif.viz.service import viz_address

COLUMNS = [
    "rep",
    "live_rms_error_m",
    "skill_uncertainty_m",
    "person_spread_m",
    "mean_det_P",
    "max_det_P",
    "rms_error_m",
    "camera_rotation_rad",
    "size_improvement",
    "enough",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=None, help="also launch this host's services of the map for the run")
    parser.add_argument("--skill", default=None, help="the skill (default: the fusion service's)")
    parser.add_argument("--reps", type=positive_int, default=3, help="repetitions, at least 1 (default 3)")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default runs/experiment-<time>)")
    parser.add_argument("--yes", action="store_true", help="do not ask before moving a real robot")
    parser.add_argument(
        "--first-duration",
        type=float,
        default=None,
        metavar="S",
        help="stop repetition 1 this long after its start (default: on Enter)",
    )
    parser.add_argument(
        "--max-duration",
        type=float,
        default=None,
        metavar="S",
        help="stop later repetitions this long after their start unless their data ended them "
        "(default: fusion's own limit)",
    )
    parser.add_argument("--json", action="store_true", help="print the table as a JSON list of rows")
    parser.add_argument(
        "--viz",
        type=port_number,
        nargs="?",
        const=DEFAULT_PORT,
        default=None,
        metavar="PORT",
        help=f"show the run live in Foxglove: laif viz on this machine, ws://localhost:PORT (default {DEFAULT_PORT})",
    )
    parser.add_argument(
        "--viz-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="laif viz's settings (e.g. its camera; default its defaults)",
    )
    connection.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    joined = connection.resolve(args)
    cell = joined.cell or DEFAULT_CELL
    out = (args.out or Path("runs") / time.strftime("experiment-%Y%m%d-%H%M%S")).resolve()
    started = time.monotonic()

    def progress(message: str) -> None:
        print(f"[{time.monotonic() - started:6.1f} s] {message}", file=sys.stderr, flush=True)

    with (
        launched(args.map, args.host, out, progress),
        viewed(args.viz, args.viz_config, cell, joined.zenoh, out, progress),
        open_session(joined.zenoh) as session,
        Bus(session, cell) as bus,
    ):
        operator = OperatorClient(bus, args.skill or "default")
        recorder = Recorder(bus)
        if args.skill is None:
            operator.skill = str(operator.status(FUSION).details.get("skill", "default"))
        confirm_motion(
            operator,
            args.yes,
            "run interactively to confirm",
            "to the reference start configurations and the camera during each repetition? Workspace clear?",
            "experiment",
        )
        stop_requested = enter_stops()
        logs = [
            run_repetition(
                f"{cell}/{operator.skill}",
                rep,
                operator,
                recorder,
                plan(rep, args.first_duration, args.max_duration),
                progress,
                stop_requested,
            )
            for rep in range(1, args.reps + 1)
        ]
    return report(out, cell, operator.skill, logs, args.json, progress)


def report(
    out: Path, cell: str, skill: str, logs: list[RepetitionLog], as_json: bool, progress: Callable[[str], None]
) -> int:
    """The run's results: ``summary.json`` and the table (or ``--json``'s rows) first, then the figures.

    The figures come last because they can fail where the results cannot (a robot PC without the ``plots``
    extra): one line says so and the results stand."""
    rows = [repetition_row(skill, log, None, logs[:i]) for i, log in enumerate(logs)]
    fractions = [theorem1_fraction(a.record, b.record) for a, b in zip(logs, logs[1:], strict=False)]  # type: ignore[arg-type]
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(
        json.dumps({"cell": cell, "skill": skill, "rows": rows, "theorem1_fraction_of_ticks": fractions}, indent=2)
    )
    if as_json:
        print(json.dumps(rows))
    else:
        print(f"\n{cell}/{skill}")
        print(format_table(rows, COLUMNS))
        if fractions:
            print(
                "phases where the skill's uncertainty (det M; det P without the spread) fell from the previous repetition: "
                + ", ".join(f"{f:.1%}" for f in fractions)
            )
    sys.stdout.flush()  # the results shown before the seconds the figures take
    try:
        figures = save_figures(out, skill, logs)
    except PlotsUnavailable as exc:
        figures = []
        progress(str(exc))
    if not as_json:
        if figures:
            print(f"figures: {', '.join(str(f) for f in figures)}")
        print(f"run folder: {out}")
    return 0


def plan(rep: int, first_duration_s: float | None, max_duration_s: float | None) -> RepetitionPlan:
    joints = REFERENCE_STARTS[(rep - 1) % len(REFERENCE_STARTS)]
    if rep == 1:
        ends = (
            "press Enter when the demonstration is over"
            if first_duration_s is None
            else (f"stops after {first_duration_s:g} s (or on Enter)")
        )
        return RepetitionPlan(joints, first_duration_s, f"demonstrate now; {ends}")
    return RepetitionPlan(joints, max_duration_s, "demonstrate now; it ends when the data says so (or on Enter)")


def enter_stops() -> threading.Event:
    """An event set whenever the operator presses Enter (a line on stdin)."""
    requested = threading.Event()

    def read() -> None:
        for _line in sys.stdin:
            requested.set()

    threading.Thread(target=read, name="enter-stops", daemon=True).start()
    return requested


@contextlib.contextmanager
def viewed(
    port: int | None,
    config: Path | None,
    cell: str,
    zenoh_settings: ZenohSettings,
    out: Path,
    progress: Callable[[str], None],
) -> Iterator[None]:
    """``laif viz`` on this machine for the run (nothing without ``--viz``); its log in the run folder."""
    if port is None:
        yield
        return
    out.mkdir(parents=True, exist_ok=True)
    with (
        open(out / "viz.log", "w") as log,
        Launcher(viz_host_map(out, cell, zenoh_settings, port, config), output=log) as launcher,
    ):
        launcher.wait_until_alive(timeout_s=30.0)
        progress(
            f"live view on {viz_address('127.0.0.1', port)} (Foxglove: Open connection -> Foxglove "
            f"WebSocket; layout deploy/foxglove/laif.json)"
        )
        yield


@contextlib.contextmanager
def launched(map_path: Path | None, host: str | None, out: Path, progress: Callable[[str], None]) -> Iterator[None]:
    """The host's services of the map for the run (nothing without ``--host``); their log in the run folder."""
    if host is None:
        yield
        return
    if map_path is None:
        raise ConsoleError("--host needs --map: which host map's services to launch")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "services.log", "w") as log, Launcher(map_path, host=host, output=log) as launcher:
        progress(f"starting the services of {host} ({', '.join(launcher.processes)})")
        launcher.wait_until_alive(timeout_s=60.0)
        yield
