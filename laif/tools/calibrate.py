"""``laif calibrate``: the camera's intrinsics and the hand-eye transform, with a ChArUco board.

    laif calibrate board -o board.png [--dpi 300]                   # the board to print
    laif calibrate intrinsics --images DIR | --video FILE [--write PERCEPTION.toml] [--check SOURCE] [--json]
    laif calibrate hand-eye --pairs FILE [--intrinsics SOURCE] [--method M] [--write ROBOT_BRIDGE.toml] [--json]
    laif calibrate hand-eye --plan [--settings ROBOT_BRIDGE.toml] [--board-at X Y Z] [--save-plan FILE]
    laif calibrate hand-eye --live --record DIR --perception PERCEPTION.toml [--settings ROBOT_BRIDGE.toml]
    laif calibrate render --out DIR                                  # synthetic views: a dry run of the above
    laif calibrate noise [--seconds 5] [--camera cam0] [--write PERCEPTION.toml] [--json] [connection options]

The board options (``--squares X Y --square-m --marker-m --dictionary
--legacy-pattern``) default to a 7 x 5 board of 40 mm squares with 30 mm
DICT_5X5_100 markers; give the *measured* square size of the print. SOURCE of
``--check``/``--intrinsics``: ``zed2-hd720``, a perception settings TOML (its
``[intrinsics]``) or the JSON of ``laif calibrate intrinsics --json``.

``noise`` identifies the camera's pixel and depth noise from a fingertip held
still in its view, on the live cell (:mod:`laif.calibration.noise`); every
observation then carries it, and fusion, its phase filter and the viewpoint use
it instead of the paper's conservative 40 px, 0.3 m.

``--write`` replaces only the ``[intrinsics]``, ``[hand_eye]`` or ``[noise]``
section of the settings file (created if missing) and keeps every other line,
comments included. See :mod:`laif.calibration` for the methods.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from laif.common.errors import LaifError
from laif.deployment import connection

METHOD_CHOICES = ("refined", "tsai", "park", "horaud", "andreff", "daniilidis")
#: Above these the methods disagree enough to distrust the calibration (the report warns).
SPREAD_WARNING_MM = 2.0
SPREAD_WARNING_DEG = 0.5


def _board_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("board (default: 7 x 5 squares of 0.04 m, 0.03 m DICT_5X5_100 markers)")
    group.add_argument("--squares", type=int, nargs=2, metavar=("X", "Y"), default=None)
    group.add_argument("--square-m", type=float, default=None, help="measured side of a square, metres")
    group.add_argument("--marker-m", type=float, default=None, help="side of a marker, metres")
    group.add_argument("--dictionary", default=None, help="ArUco dictionary, e.g. DICT_5X5_100")
    group.add_argument(
        "--legacy-pattern",
        action="store_true",
        default=None,
        help="a board by OpenCV < 4.6 or calib.io (matters for an even number of rows)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    board = sub.add_parser("board", help="write the board's image to print (at its real size for --dpi)")
    board.add_argument("-o", "--output", type=Path, required=True, help="image file (.png)")
    board.add_argument("--dpi", type=int, default=300, help="printer resolution (default 300)")
    _board_arguments(board)

    intrinsics = sub.add_parser("intrinsics", help="the camera's intrinsics and distortion from views of the board")
    source = intrinsics.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", type=Path, metavar="DIR", help="a folder of images of the board")
    source.add_argument("--video", type=Path, metavar="FILE", help="a video of the board")
    intrinsics.add_argument("--every", type=int, default=15, metavar="N", help="video: every N-th frame (15)")
    intrinsics.add_argument("--max-views", type=int, default=60, help="video: at most this many frames (60)")
    intrinsics.add_argument(
        "--write", type=Path, metavar="PERCEPTION.toml", help="write [intrinsics] into this perception settings file"
    )
    intrinsics.add_argument(
        "--check", metavar="SOURCE", help="measure this (factory) calibration against the board: zed2-hd720 or a file"
    )
    intrinsics.add_argument("--fix-k3", action="store_true", help="keep k3 at 0 (few or central views)")
    intrinsics.add_argument("--zero-tangential", action="store_true", help="keep p1 = p2 = 0")
    intrinsics.add_argument("--json", action="store_true", help="print one JSON object")
    _board_arguments(intrinsics)

    hand_eye = sub.add_parser("hand-eye", help="the flange-from-camera transform (AX = XB) from robot poses")
    mode = hand_eye.add_mutually_exclusive_group(required=True)
    mode.add_argument("--pairs", type=Path, metavar="FILE", help="recorded pairs (JSON or CSV, images beside it)")
    mode.add_argument("--plan", action="store_true", help="print the planned robot poses (and --save-plan them)")
    mode.add_argument(
        "--live",
        action="store_true",
        help="move the robot through the plan, record the pairs into --record DIR, then solve",
    )
    hand_eye.add_argument(
        "--intrinsics",
        metavar="SOURCE",
        help="the camera's intrinsics (default: the pairs file's): zed2-hd720 or a file",
    )
    hand_eye.add_argument(
        "--method",
        choices=METHOD_CHOICES,
        default="refined",
        help="the solution to write (default refined: the best method refined on the reprojection error)",
    )
    hand_eye.add_argument(
        "--write", type=Path, metavar="ROBOT_BRIDGE.toml", help="write [hand_eye] into this robot bridge settings file"
    )
    hand_eye.add_argument(
        "--settings",
        type=Path,
        metavar="ROBOT_BRIDGE.toml",
        help="the robot bridge settings: start configuration, nominal [hand_eye], [kinematics], "
        "limits, cell (default for --pairs: the --write file)",
    )
    hand_eye.add_argument(
        "--board-at",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="--plan: the board's centre in the base frame (default the pivot 0.27 0.15 0)",
    )
    hand_eye.add_argument(
        "--start",
        type=float,
        nargs=6,
        metavar="Q",
        default=None,
        help="the configuration to plan from (default the settings' start)",
    )
    hand_eye.add_argument("--poses", type=int, default=12, help="planned poses (12)")
    hand_eye.add_argument("--distance", type=float, default=0.4, help="camera to board centre, m (0.4)")
    hand_eye.add_argument("--cap-deg", type=float, default=30.0, help="half-angle of the cap of views (30)")
    hand_eye.add_argument("--roll-deg", type=float, default=30.0, help="largest turn about the optical axis (30)")
    hand_eye.add_argument("--save-plan", type=Path, metavar="FILE", help="--plan: write the plan as JSON")
    hand_eye.add_argument("--record", type=Path, metavar="DIR", help="--live: folder of the recorded pairs")
    hand_eye.add_argument(
        "--perception",
        type=Path,
        metavar="PERCEPTION.toml",
        help="--live: the camera (its [source], and [intrinsics] if set)",
    )
    hand_eye.add_argument("--speed-scale", type=float, default=0.5, help="--live: of the move_to speed (0.5)")
    hand_eye.add_argument(
        "--settle-s", type=float, default=0.5, help="--live: wait this long at rest before the image (0.5 s)"
    )
    hand_eye.add_argument("--yes", action="store_true", help="--live: do not ask before moving the robot")
    hand_eye.add_argument("--json", action="store_true", help="print one JSON object")
    _board_arguments(hand_eye)
    # --live: how to reach the cell (the operator's identity; the cell defaults to the --settings file's).
    connection.add_arguments(hand_eye)

    noise = sub.add_parser("noise", help="the camera's pixel and depth noise from a fingertip held still in view")
    noise.add_argument("--seconds", type=float, default=5.0, help="how long to watch the still fingertip (5 s)")
    noise.add_argument("--camera", default="cam0", help="the camera (its fingertip observations' key)")
    noise.add_argument(
        "--write",
        type=Path,
        metavar="PERCEPTION.toml",
        help="write [noise] into this perception settings file (restart perception to use it)",
    )
    noise.add_argument("--json", action="store_true", help="print one JSON object")
    connection.add_arguments(noise)

    render = sub.add_parser("render", help="synthetic views of the board (known answers) for a dry run")
    render.add_argument("--out", type=Path, required=True, help="folder to write")
    render.add_argument("--views", type=int, default=15, help="intrinsics views (15)")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument(
        "--settings",
        type=Path,
        metavar="ROBOT_BRIDGE.toml",
        help="start configuration and nominal [hand_eye] of the plan",
    )
    _board_arguments(render)


def main(args: argparse.Namespace) -> int:
    if args.action == "noise":
        return _noise_main(args)
    try:
        import cv2  # noqa: F401
    except ImportError:
        raise LaifError("laif calibrate needs OpenCV: pip install '.[perception]'") from None
    actions = {"board": _board_main, "intrinsics": _intrinsics_main, "hand-eye": _hand_eye_main, "render": _render_main}
    return actions[args.action](args)


def _noise_main(args: argparse.Namespace) -> int:
    from laif.calibration.noise import identify_on_cell
    from laif.calibration.settings_file import check_writable, write_section
    from laif.common.bus import Bus, open_session

    if not args.seconds > 0:
        raise LaifError(f"--seconds {args.seconds:g}: must be positive")
    if args.write is not None:
        check_writable(args.write)
    joined = connection.resolve(args)
    with open_session(joined.zenoh) as session:
        cell = joined.cell or connection.only_alive_cell(session, "watch")
        with Bus(session, cell) as bus:
            print(
                f"hold the fingertip still in view of {args.camera} (camera still) for {args.seconds:g} s ...",
                file=sys.stderr,
            )
            found = identify_on_cell(bus, args.camera, args.seconds)
    noise = found.noise
    if args.write is not None:
        write_section(
            args.write,
            "noise",
            noise.model_dump(),
            [
                f"identified by laif calibrate noise at {_stamp()} from {found.frames} frames of a still fingertip "
                f"({found.depth_frames} with depth); each std known to about {100 * found.relative_std_error:.0f} %"
            ],
        )
    if args.json:
        _print_json({**found.as_dict(), "written": None if args.write is None else str(args.write)})
        return 0
    print(
        f"{args.camera}: pixel noise {noise.sigma_u_px:.2f} px (u), {noise.sigma_v_px:.2f} px (v), depth noise "
        f"{noise.sigma_depth_m * 1e3:.1f} mm, from {found.frames} frames ({found.depth_frames} with depth, "
        f"{100 * found.depth_hole_fraction:.0f} % holes), each to about {100 * found.relative_std_error:.0f} %"
    )
    if args.write is not None:
        print(f"wrote [noise] into {args.write}: restart perception to use it")
    return 0


# -- shared ----------------------------------------------------------------------------------------------


def _board_settings(args: argparse.Namespace, base: Any = None) -> Any:
    """The board of the command line, over ``base`` (a pairs file's board) or the defaults."""
    from pydantic import ValidationError

    from laif.calibration.board import BoardSettings
    from laif.calibration.errors import CalibrationError

    values = (base or BoardSettings()).model_dump()
    if args.squares is not None:
        values["squares_x"], values["squares_y"] = args.squares
    for option, field in (
        ("square_m", "square_m"),
        ("marker_m", "marker_m"),
        ("dictionary", "dictionary"),
        ("legacy_pattern", "legacy_pattern"),
    ):
        if getattr(args, option) is not None:
            values[field] = getattr(args, option)
    try:
        return BoardSettings.model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise CalibrationError(f"board: {'.'.join(map(str, first['loc'])) or 'settings'}: {first['msg']}") from None


def _stamp() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2))


# -- board ----------------------------------------------------------------------------------------------


def _board_main(args: argparse.Namespace) -> int:
    import cv2

    from laif.calibration.errors import CalibrationError

    settings = _board_settings(args)
    pixels_per_square = max(8, round(settings.square_m / 0.0254 * args.dpi))
    image = settings.board().image(pixels_per_square, margin_px=max(8, round(0.01 / 0.0254 * args.dpi)))  # 1 cm
    args.output.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.output), image):
        raise CalibrationError(f"cannot write {args.output} (use .png)")
    width_m, height_m = (
        image.shape[1] / pixels_per_square * settings.square_m,
        image.shape[0] / pixels_per_square * settings.square_m,
    )
    print(
        f"wrote {args.output}: {settings.squares_x} x {settings.squares_y} squares of "
        f"{settings.square_m * 1e3:g} mm, "
        f"{settings.dictionary}, {width_m * 1e3:.0f} x {height_m * 1e3:.0f} mm with a 1 cm margin at {args.dpi} dpi; "
        "print it flat and rigid (scaled to fit the page if need be), then measure a square and give --square-m"
    )
    return 0


# -- intrinsics -------------------------------------------------------------------------------------------


def _intrinsics_main(args: argparse.Namespace) -> int:
    from laif.calibration.camera import load_intrinsics
    from laif.calibration.errors import CalibrationError
    from laif.calibration.images import folder_images, video_frames
    from laif.calibration.intrinsics import calibrate, check_factory
    from laif.calibration.settings_file import check_writable, write_section

    check_writable(args.write)
    board = _board_settings(args).board()
    if args.images is not None:
        images = list(folder_images(args.images))
        where = str(args.images)
    else:
        images = list(video_frames(args.video, every=max(1, args.every), limit=args.max_views))
        where = str(args.video)
    factory = load_intrinsics(args.check) if args.check else None
    report: dict[str, Any] = {"source": where, "views": len(images)}
    result = None
    try:
        result = calibrate(board, images, fix_k3=args.fix_k3, zero_tangential=args.zero_tangential)
    except CalibrationError:
        if factory is None or args.write is not None:
            raise
    if result is not None:
        report["intrinsics"] = result.camera_intrinsics().model_dump(mode="json")
        report["calibration"] = result.model_dump(mode="json")
    if factory is not None:
        report["check"] = {"source": args.check, **check_factory(images, factory, board).model_dump(mode="json")}
    if args.write is not None and result is not None:
        values = result.camera_intrinsics().model_dump(mode="json")
        values = {
            key: (round(v, 4) if key.endswith("_px") and isinstance(v, float) else v) for key, v in values.items()
        }
        values["distortion_k1_k2_p1_p2_k3"] = [round(v, 8) for v in values["distortion_k1_k2_p1_p2_k3"]]
        created = write_section(
            args.write,
            "intrinsics",
            values,
            [
                f"laif calibrate intrinsics, {_stamp()}: {result.views_used} views of {where}, "
                f"RMS reprojection error {result.rms_px:.3f} px, coverage {result.coverage:.0%}"
            ],
        )
        report["written"] = {"file": str(args.write), "section": "intrinsics", "created": created}
    if args.json:
        _print_json(report)
    else:
        _print_intrinsics(report, result)
    return 0


def _print_intrinsics(report: dict[str, Any], result: Any) -> None:
    if result is not None:
        std = result.std_fx_fy_cx_cy_px
        k1, k2, p1, p2, k3 = result.distortion_k1_k2_p1_p2_k3
        print(
            f"intrinsics from {result.views_used} of {report['views']} views ({report['source']}), "
            f"{result.width_px} x {result.height_px}: RMS reprojection error {result.rms_px:.3f} px, "
            f"corners over {result.coverage:.0%} of the image"
        )
        print(
            f"  fx {result.fx_px:.3f} +- {std[0]:.3f}  fy {result.fy_px:.3f} +- {std[1]:.3f}  "
            f"cx {result.cx_px:.3f} +- {std[2]:.3f}  cy {result.cy_px:.3f} +- {std[3]:.3f} px"
        )
        print(f"  distortion k1 {k1:.6f}  k2 {k2:.6f}  p1 {p1:.6f}  p2 {p2:.6f}  k3 {k3:.6f}")
        if result.coverage < 0.75:
            print("  warning: the corners covered little of the image; add views with the board in the corners")
        for view in result.views:
            detail = f"{view.rms_px:.3f} px (largest {view.max_px:.3f})" if view.used else f"not used: {view.reason}"
            print(f"  {view.name}: {view.corners} corners, {detail}")
    if "check" in report:
        check = report["check"]
        print(
            f"check of {check['source']}: RMS reprojection error {check['rms_px']:.3f} px, largest "
            f"{check['max_px']:.3f} px over {check['views_used']} views"
        )
        if result is not None:
            given = check["intrinsics"]
            print(
                "  this calibration - the checked one: "
                + "  ".join(
                    f"{name} {getattr(result, name + '_px') - given[name + '_px']:+.3f} px"
                    for name in ("fx", "fy", "cx", "cy")
                )
            )
    if "written" in report:
        written = report["written"]
        print(f"wrote [intrinsics] to {written['file']}" + (" (new file)" if written["created"] else ""))


# -- hand-eye ---------------------------------------------------------------------------------------------


def _hand_eye_main(args: argparse.Namespace) -> int:
    if args.plan:
        return _plan_main(args)
    if args.live:
        return _live_main(args)
    return _solve_main(args, args.pairs)


def _plan_settings(args: argparse.Namespace, settings: Any, centre: Any = None, normal: Any = None) -> Any:
    from pydantic import ValidationError

    from laif.calibration.errors import CalibrationError
    from laif.calibration.plan import PlanSettings

    values: dict[str, Any] = {
        "distance_m": args.distance,
        "cap_deg": args.cap_deg,
        "roll_deg": args.roll_deg,
        "poses": args.poses,
        "min_camera_height_m": settings.limits.min_camera_height_m,
        "joint_margin_rad": settings.limits.joint_position_margin_rad,
    }
    if centre is not None:
        values["board_centre_m"] = tuple(float(v) for v in centre)
    elif args.board_at is not None:
        values["board_centre_m"] = tuple(args.board_at)
    if normal is not None:
        values["board_normal"] = tuple(float(v) for v in normal)
    try:
        return PlanSettings.model_validate(values)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise CalibrationError(f"plan: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None


def _plan_main(args: argparse.Namespace) -> int:
    from laif.calibration.bridge import bridge_kinematics, nominal_hand_eye, robot_settings
    from laif.calibration.plan import plan

    settings = robot_settings(args.settings)
    start = args.start or settings.start_joint_positions_rad
    result = plan(_plan_settings(args, settings), start, bridge_kinematics(settings, nominal_hand_eye(settings)))
    document = result.model_dump(mode="json")
    if args.save_plan is not None:
        args.save_plan.parent.mkdir(parents=True, exist_ok=True)
        args.save_plan.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    if args.json:
        _print_json(document)
        return 0
    centre = result.settings.board_centre_m
    print(
        f"{len(result.poses)} poses on a {result.settings.cap_deg:g} deg cap at {result.settings.distance_m:g} m "
        f"from the board centre {list(centre)} (base frame), from q = {list(start)}"
    )
    for pose in result.poses:
        print(
            f"  pose {pose.index:2d}: q = [{', '.join(f'{q:.4f}' for q in pose.joints_rad)}]  camera at "
            f"[{', '.join(f'{v:.3f}' for v in pose.camera_translation_m)}]"
        )
    for reason in result.left_out:
        print(f"  left out: {reason}")
    if args.save_plan is not None:
        print(f"wrote {args.save_plan}")
    return 0


def _solve_main(args: argparse.Namespace, pairs_path: Path) -> int:
    from laif.calibration import transforms as tf
    from laif.calibration.bridge import bridge_kinematics, robot_settings
    from laif.calibration.camera import load_intrinsics
    from laif.calibration.pairs import load_pairs
    from laif.calibration.settings_file import check_writable, write_section
    from laif.calibration.solve import solve_pairs

    check_writable(args.write)
    # The joints go through the kinematics of the bridge that will use the result: --settings, else --write's file.
    robot_file = args.settings or (args.write if args.write is not None and args.write.exists() else None)
    kinematics = bridge_kinematics(robot_settings(robot_file) if robot_file is not None else None)
    recorded = load_pairs(pairs_path)
    board = _board_settings(args, recorded.board).board()
    intrinsics = load_intrinsics(args.intrinsics) if args.intrinsics is not None else None
    solution = solve_pairs(recorded, pairs_path, board, intrinsics, kinematics, args.method)
    views, result = solution
    report = solution.report(pairs_path, recorded)
    if args.write is not None:
        values, comments = solution.hand_eye_section(pairs_path, _stamp())
        created = write_section(args.write, "hand_eye", values, comments)
        report["written"] = {"file": str(args.write), "section": "hand_eye", "created": created}
    if args.json:
        _print_json(report)
        return 0
    print(
        f"hand-eye from {result.pairs_used} of {len(recorded.pairs)} pairs ({pairs_path}); the flange turned by up "
        f"to {result.rotation_spread_deg:.1f} deg"
    )
    for view in views:
        if not view.used:
            print(f"  {view.name}: not used: {view.reason}")
    print(f"  {'method':<11}{'translation (mm)':<30}{'rotation (deg, about xyz)':<30}residuals mm / deg / px")
    for method in result.methods:
        if method.error:
            print(f"  {method.method:<11}no solution: {method.error}")
            continue
        x = method.transform()
        rotvec = tf.rotation_vector_deg(x)
        translation_mm = ", ".join(f"{v * 1e3:8.3f}" for v in x[:3, 3])
        print(
            f"  {method.method:<11}[{translation_mm}]  [{', '.join(f'{v:7.3f}' for v in rotvec)}]   "
            f"{method.residual_translation_mm:.3f} / {method.residual_rotation_deg:.4f} / "
            f"{method.reprojection_rms_px if method.reprojection_rms_px is not None else float('nan'):.3f}"
        )
    print(f"  spread of the methods: {result.spread_translation_mm:.3f} mm, {result.spread_rotation_deg:.4f} deg")
    if result.spread_translation_mm > SPREAD_WARNING_MM or result.spread_rotation_deg > SPREAD_WARNING_DEG:
        print("  warning: the methods disagree; record more poses that turn the camera more, about several axes")
    print(
        f"{result.method}: translation_m = {[round(v, 6) for v in result.translation_m]}, "
        f"quat_wxyz = {[round(v, 8) for v in result.quat_wxyz]}"
    )
    if "written" in report:
        written = report["written"]
        print(f"wrote [hand_eye] to {written['file']}" + (" (new file)" if written["created"] else ""))
    return 0


def _live_main(args: argparse.Namespace) -> int:
    """Move the robot through the plan with the operator client, record the pairs, solve."""
    from laif.calibration import live
    from laif.calibration.bridge import bridge_kinematics, nominal_hand_eye, robot_settings
    from laif.calibration.errors import CalibrationError
    from laif.calibration.settings_file import check_writable
    from laif.client.operator import OperatorClient
    from laif.common.bus import Bus, open_session

    if args.record is None or args.perception is None:
        raise CalibrationError("--live needs --record DIR (where the pairs go) and --perception FILE (the camera)")
    check_writable(args.write)
    settings = robot_settings(args.settings)
    board_settings = _board_settings(args)
    # The operator's identity (laif certs' operator.json5), not the robot bridge's own from its settings file.
    reach = connection.resolve(args)
    zenoh, cell = reach.zenoh, reach.cell or settings.cell
    kinematics = bridge_kinematics(settings, nominal_hand_eye(settings))
    camera = live.open_camera(args.perception, cell)
    try:
        session = open_session(zenoh)
        try:
            with Bus(session, cell) as bus:
                start = tuple(args.start or settings.start_joint_positions_rad)
                print(f"cell {cell}: the robot goes to the start configuration {list(start)}", file=sys.stderr)
                pairs_path = live.record_live(
                    OperatorClient(bus),
                    camera,
                    start,
                    kinematics,
                    board_settings,
                    lambda centre, normal: _plan_settings(args, settings, centre, normal),
                    args.record,
                    args.speed_scale,
                    args.settle_s,
                    lambda question: args.yes or _confirm(question),
                    lambda line: print(line, file=sys.stderr),
                )
        finally:
            session.close()
    finally:
        camera.close()
    if pairs_path is None:
        return 1
    return _solve_main(args, pairs_path)


def _confirm(question: str) -> bool:
    try:
        answer = input(f"{question} [y/N] ")
    except EOFError:
        answer = ""
    if answer.strip().lower() not in ("y", "yes"):
        print("not moved", file=sys.stderr)
        return False
    return True


# -- render -----------------------------------------------------------------------------------------------


def _render_main(args: argparse.Namespace) -> int:
    from laif.calibration.bridge import nominal_hand_eye, robot_settings
    from laif.calibration.synthetic import write_dry_run
    from laif.common.reference import ZED2_HD720

    settings = robot_settings(args.settings)
    written = write_dry_run(
        args.out,
        _board_settings(args),
        ZED2_HD720,
        settings.start_joint_positions_rad,
        nominal_hand_eye(settings),
        views=args.views,
        seed=args.seed,
    )
    print(
        f"wrote {args.views} intrinsics views to {written['intrinsics']}, hand-eye pairs to {written['pairs']} "
        f"and the true values to {written['truth']} (ZED 2 HD720 with its distortion); try:"
    )
    print(f"  laif calibrate intrinsics --images {written['intrinsics']} --check zed2-hd720")
    print(f"  laif calibrate hand-eye --pairs {written['pairs']}")
    return 0
