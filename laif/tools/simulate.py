"""``laif simulate``: the whole method in one process, without Zenoh, on a simulated scene.

``paper2d`` is the reference planar study; ``paper3d`` the paper's experiment
(fingertip on a table, eye-in-hand camera), with and without the occluder.
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from laif.common.errors import SettingsError
from laif.common.human import HumanSettings
from laif.simulation.metrics import format_table
from laif.simulation.paper2d import Paper2DSettings, simulate_paper2d
from laif.simulation.paper3d import EXPERIMENTS, Paper3DSettings, simulate_paper3d
from laif.tools.arguments import positive_int

COLUMNS = ["rep", "mean_det_P", "max_det_P", "rms_error_m", "nees_mean", "sensor_rotation_rad"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", default="paper3d", choices=["paper2d", "paper3d"])
    parser.add_argument(
        "--reps",
        type=positive_int,
        default=None,
        help="repetitions, at least 1 (default: 10 for paper2d, 3 for paper3d)",
    )
    parser.add_argument("--passive", action="store_true", help="fixed sensor instead of the active one")
    parser.add_argument(
        "--paper",
        action="store_true",
        help="the paper's options: eq. (11) gradient of det P with its gain, Q = previous P",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", choices=["on", "off"], default="on", help="paper2d: the measurement noise burst")
    parser.add_argument("--experiment", choices=[*EXPERIMENTS, "both"], default="both", help="paper3d experiment")
    parser.add_argument(
        "--human",
        choices=["same", "variable"],
        default="same",
        help="paper3d: the person repeats at the same pace, or varies (pace, start, warp, "
        "a few mm of path, tremor; seeded)",
    )
    parser.add_argument(
        "--human-file",
        type=Path,
        default=None,
        help="paper3d: play back recorded demonstrations (CSV or NPY of t_s, x_m, y_m, z_m[, repetition])",
    )
    parser.add_argument(
        "--human-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="paper3d: one setting of the simulated human, e.g. pace_min=0.6 (repeatable)",
    )
    parser.add_argument(
        "--align",
        choices=["on", "off"],
        default=None,
        help="paper3d: align each repetition to the model in phase (on, the lab's default) or fuse "
        "it on the clock (off, the paper's; the default with --paper)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON list of per-repetition objects")


def simulate(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Per-repetition rows of the chosen scenario."""
    active = not args.passive
    if args.scenario == "paper2d":
        overrides = {"noise": args.noise == "on"}
        settings2d = Paper2DSettings.paper(**overrides) if args.paper else Paper2DSettings(**overrides)
        reps = 10 if args.reps is None else args.reps
        return [r.report.as_dict() for r in simulate_paper2d(reps, settings2d, active, args.seed)]
    settings3d = Paper3DSettings.paper() if args.paper else Paper3DSettings()
    settings3d = replace(settings3d, human=human_settings(args))
    if args.align is not None:
        settings3d = settings3d.with_repetition(align=args.align == "on")
    experiments = EXPERIMENTS if args.experiment == "both" else (args.experiment,)
    rows: list[dict[str, Any]] = []
    for experiment in experiments:
        for rep in simulate_paper3d(3 if args.reps is None else args.reps, experiment, settings3d, active, args.seed):
            rows.append(
                {
                    "experiment": experiment,
                    **rep.report.as_dict(),
                    "rms_error_occluded_m": rep.rms_error_occluded_m,
                    "goal_error_m": rep.goal_error_m,
                    "duration_s": rep.t_s[-1],
                    "end": rep.end_reason,
                }
            )
    return rows


def human_settings(args: argparse.Namespace) -> HumanSettings:
    """The simulated human of ``--human``, ``--human-file`` and ``--human-param``.

    Raises
    ------
    SettingsError
        Naming the parameter that is malformed, unknown or out of range.
    """
    values: dict[str, Any] = {"kind": "playback" if args.human_file else args.human, "playback_file": args.human_file}
    for item in args.human_param:
        name, separator, value = item.partition("=")
        if not separator:
            raise SettingsError(f"--human-param {item!r}: expected NAME=VALUE")
        values[name.strip()] = value.strip()
    try:
        return HumanSettings.model_validate(values)
    except ValidationError as error:
        first = error.errors(include_url=False)[0]
        if not first["loc"]:  # a check across fields
            raise SettingsError(f"--human-param: {first['msg'].removeprefix('Value error, ')}") from None
        name = ".".join(str(part) for part in first["loc"])
        raise SettingsError(f"--human-param {name} = {first.get('input')!r}: {first['msg']}") from None


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING)
    rows = simulate(args)
    if args.json:
        print(json.dumps(rows))
        return 0
    mode = ("passive" if args.passive else "active") + (", paper options" if args.paper else "")
    if args.scenario == "paper3d":
        mode += f", human {'from ' + str(args.human_file) if args.human_file else args.human}, align {args.align}"
    print(f"laif simulate {args.scenario} ({mode}, seed {args.seed})")
    columns = (["experiment"] if args.scenario == "paper3d" else []) + COLUMNS
    if args.scenario == "paper3d":
        columns += ["rms_error_occluded_m", "goal_error_m", "duration_s", "end"]
    print(format_table(rows, columns))
    return 0
