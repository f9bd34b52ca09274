"""``laif demo``: the paper's two experiments through the real services over Zenoh, in simulation.

Writes a run folder (model stores, ``summary.json``, figures, service logs)
and prints the table per experiment and repetition.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from laif.demo.run import EXPERIMENTS, DemoOptions, run_demo
from laif.simulation.metrics import format_table
from laif.tools.arguments import port_number, positive_int
from laif.viz.launch import DEFAULT_PORT

COLUMNS = [
    "experiment",
    "rep",
    "live_rms_error_m",
    "nees_mean",
    "skill_error_m",
    "rms_error_occluded_m",
    "skill_uncertainty_m",
    "person_spread_m",
    "mean_det_P",
    "camera_rotation_rad",
    "enough",
]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--reps", type=positive_int, default=3, help="repetitions per experiment, at least 1 (default 3)"
    )
    parser.add_argument("--passive", action="store_true", help="fixed camera (the viewpoint service publishes nothing)")
    parser.add_argument("--experiment", choices=[*EXPERIMENTS, "both"], default="both")
    parser.add_argument("--out", type=Path, default=None, help="run folder (default runs/demo-<time>)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated camera")
    parser.add_argument("--json", action="store_true", help="print the table as a JSON list of rows")
    parser.add_argument(
        "--viz",
        type=port_number,
        nargs="?",
        const=DEFAULT_PORT,
        default=None,
        metavar="PORT",
        help=f"show the run live in Foxglove: laif viz on ws://localhost:PORT (default {DEFAULT_PORT})",
    )


def main(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    options = DemoOptions(
        out=out.resolve(),
        reps=args.reps,
        passive=args.passive,
        seed=args.seed,
        experiments=EXPERIMENTS if args.experiment == "both" else (args.experiment,),
        viz_port=args.viz,
    )
    started = time.monotonic()

    def progress(message: str) -> None:
        print(f"[{time.monotonic() - started:6.1f} s] {message}", file=sys.stderr, flush=True)

    result = run_demo(options, progress)
    if args.json:
        print(json.dumps(result.rows))
        return 0
    for experiment in options.experiments:
        rows = [r for r in result.rows if r["experiment"] == experiment]
        print(f"\n{experiment} ({'passive' if args.passive else 'active'} camera)")
        print(format_table(rows, COLUMNS[1:]))
        fractions = result.theorem1.get(experiment, [])
        if fractions:
            print(
                "phases where the skill's uncertainty (det M; det P without the spread) fell from the previous repetition: "
                + ", ".join(f"{f:.1%}" for f in fractions)
            )
        enough = next((r["rep"] for r in rows if r.get("enough")), None)
        print(
            f"enough repetitions: fusion said after repetition {enough} that another would add little"
            if enough is not None
            else "enough repetitions: every repetition still improved the estimate (fusion's enough_size_improvement)"
        )
    print(f"\nrun folder: {options.out}")
    return 0
