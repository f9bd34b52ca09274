"""``laif record``: record the pipeline's Zenoh traffic to MCAP, and inspect, repair or build recordings.

    laif record -o FILE.mcap [--cell CELL] [--map MAP] [--connect ENDPOINT ...] [--zenoh-config FILE]
                [--keys KEYEXPR ...] [--duration S]
    laif record info FILE.mcap [--json]
    laif record repair FILE.mcap -o FIXED.mcap
    laif record export-foxglove FILE.mcap -o SCENE.mcap [--camera cam0]
    laif record frames VIDEO -o FRAMES.mcap [--cell sim] [--camera cam0] [--format png|jpeg] [--depth D]

Recording subscribes to ``laif/<cell>/**`` (``--cell``; default the host
map's cell, else the one cell alive on the router, else an error naming the
cells it sees; ``--cell '*'`` records every cell; ``--keys`` replaces the
subscription; the connection options are :mod:`laif.deployment.connection`'s)
until Ctrl-C/SIGTERM (or ``--duration``), and
then writes the summary. See :mod:`laif.recording.recorder` for what is
recorded and :mod:`laif.common.recording.writer` for the format and what survives a
crash. ``info`` lists the channels, counts, rates, durations, the recorded
services and any damage (exit code 1 for a damaged file); ``repair``
rewrites what can be read of a damaged file as a complete MCAP; ``export-foxglove``
adds the Foxglove scene (:mod:`laif.viz.export`; ``--foxglove`` records it
live); ``frames``
writes camera frames for the perception ``mcap`` source.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from laif.common.bus import open_session
from laif.common.recording.copy import copy_recording
from laif.common.recording.errors import RecordingError
from laif.common.recording.reader import McapFile
from laif.common.service import install_stop_signals
from laif.deployment import connection


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, default=None, help="the recording to write (.mcap)")
    connection.add_arguments(parser)  # --cell: laif/<cell>/** ('*': every cell); default the map's, else the
    # only cell alive on the router
    parser.add_argument(
        "--keys", nargs="+", metavar="KEYEXPR", default=None, help="key expressions to record instead of laif/<cell>/**"
    )
    parser.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd")
    parser.add_argument(
        "--chunk-size",
        type=int,
        default=1024 * 1024,
        metavar="BYTES",
        help="uncompressed bytes per chunk (default 1 MiB)",
    )
    parser.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="write the open chunk at least this often: at most this much is lost in a crash",
    )
    parser.add_argument("--fsync", action="store_true", help="fsync at every flush (survives power loss too)")
    parser.add_argument(
        "--unknown",
        choices=("record", "skip"),
        default="record",
        help="keys not in the registry: record raw JSON (default) or skip",
    )
    parser.add_argument(
        "--no-queries", action="store_true", help="do not query the services' statuses and stored models"
    )
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this long")
    parser.add_argument("--force", action="store_true", help="overwrite an existing recording")
    parser.add_argument(
        "--foxglove",
        action="store_true",
        help="also write the Foxglove scene channels live (the file opens as a 3-D scene)",
    )
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    info = sub.add_parser("info", help="channels, counts, durations and damage of a recording")
    info.add_argument("file", type=Path)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    repair = sub.add_parser("repair", help="rewrite what can be read of a damaged recording as a complete MCAP")
    repair.add_argument("file", type=Path)
    repair.add_argument("-o", "--output", dest="repaired", type=Path, required=True)
    export = sub.add_parser(
        "export-foxglove",
        help="a copy of a recording with the Foxglove scene channels added "
        "(3-D view, det P plots, image, events; laif.viz.export)",
    )
    export.add_argument("file", type=Path)
    export.add_argument("-o", "--output", dest="exported", type=Path, required=True)
    export.add_argument(
        "--camera",
        dest="export_camera",
        default=None,
        help="the camera whose observations are drawn (default: every camera's)",
    )
    frames = sub.add_parser("frames", help="write video/image frames as CompressedImage messages (mcap source)")
    frames.add_argument("source", type=Path, help="video file, image, or folder of images")
    frames.add_argument("-o", "--output", dest="frames_output", type=Path, required=True)
    frames.add_argument("--cell", dest="frames_cell", default="sim")
    frames.add_argument("--camera", default="cam0")
    frames.add_argument("--format", choices=("png", "jpeg"), default="png", help="png is lossless (default)")
    frames.add_argument("--quality", type=int, default=90, help="JPEG quality")
    frames.add_argument("--fps", type=float, default=None, help="frame rate of the stamps (default: the video's)")
    frames.add_argument("--max-frames", type=int, default=None)
    frames.add_argument(
        "--depth", default=None, help="constant depth in metres, or 16-bit depth image(s) in mm aligned to the frames"
    )


def main(args: argparse.Namespace) -> int:
    if args.action == "info":
        return info_main(args)
    if args.action == "repair":
        return repair_main(args)
    if args.action == "frames":
        return frames_main(args)
    if args.action == "export-foxglove":
        return export_main(args)
    if args.output is None:
        raise RecordingError("say where to write: laif record -o FILE.mcap (or: laif record info FILE)")
    if args.output.exists() and not args.force:
        raise RecordingError(f"{args.output} exists: choose another name or pass --force to overwrite it")
    return record_main(args)


def record_main(args: argparse.Namespace) -> int:
    from laif.recording.recorder import McapRecorder

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = threading.Event()
    restore = install_stop_signals(stop)
    joined = connection.resolve(args)
    try:
        with open_session(joined.zenoh) as session:
            cell = joined.cell if joined.cell is not None else recorded_cell(session)
            recorder = McapRecorder(
                session,
                args.output,
                cell,
                args.keys,
                args.compression,
                args.chunk_size,
                args.flush_interval,
                args.fsync,
                args.unknown,
                not args.no_queries,
                foxglove=args.foxglove,
            )
            recorder.start()
            deadline = None if args.duration is None else time.monotonic() + args.duration
            try:
                while not recorder.failed and not stop.wait(
                    0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic()))
                ):
                    if deadline is not None and time.monotonic() >= deadline:
                        break
            finally:
                stats = recorder.stop()
    finally:
        restore()
    print(json.dumps({"file": str(args.output), **stats.as_dict()}))
    return 0


def recorded_cell(session: zenoh.Session) -> str:
    """Without ``--cell`` or a map: the one cell alive on the router (an error naming them when it is not one)."""
    cell = connection.only_alive_cell(session, "record", "choose one with --cell ('*' records all)")
    logging.getLogger("laif.record").info("recording cell %s (the only one alive on the router)", cell)
    return cell


def info_main(args: argparse.Namespace) -> int:
    with McapFile(args.file) as file:
        summary = file.info()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_info(summary))
    return 0 if not summary["problems"] else 1


def format_info(summary: dict[str, Any]) -> str:
    lines = [
        f"{summary['file']}: {summary['messages']} messages, {summary['duration_s']:.3f} s, "
        f"{summary['bytes'] / 1e6:.2f} MB, " + ("complete" if summary["complete"] else "DAMAGED / not closed")
    ]
    recording = summary["recording"]
    if recording:
        lines.append(
            f"  recorded by {recording.get('software', '?')} {recording.get('version', '?')} "
            f"(cell {recording.get('cell', '?')}, keys {recording.get('keys', '?')})"
        )
    if summary["services"]:
        lines.append(f"  service settings recorded: {', '.join(summary['services'])}")
    width = max((len(c["topic"]) for c in summary["channels"]), default=10)
    for channel in summary["channels"]:
        rate = f"{channel['rate_hz']:8.1f} Hz" if channel["rate_hz"] else "        - "
        lines.append(
            f"  {channel['topic']:{width}s}  {channel['messages']:8d} msgs  {rate}  "
            f"{channel['duration_s']:8.3f} s  {channel['schema'] or '(no schema)'}"
            + ("  [reply]" if channel["kind"] == "reply" else "")
        )
    if summary["attachments"]:
        lines.append(f"  attachments: {', '.join(summary['attachments'])}")
    for problem in summary["problems"]:
        lines.append(f"  problem: {problem}")
    return "\n".join(lines)


def repair_main(args: argparse.Namespace) -> int:
    result = copy_recording(args.file, args.repaired)
    for problem in result["problems"]:
        print(f"recovered around: {problem}")
    print(f"wrote {result['messages']} messages to {args.repaired}")
    return 0


def export_main(args: argparse.Namespace) -> int:
    from laif.viz.export import export_foxglove

    if args.exported.exists() and not args.force:
        raise RecordingError(f"{args.exported} exists: choose another name or pass --force to overwrite it")
    started = time.monotonic()
    result = export_foxglove(args.file, args.exported, camera=args.export_camera)
    for problem in result["problems"]:
        print(f"recovered around: {problem}")
    print(
        f"wrote {result['messages']} recorded and {result['scene_messages']} scene messages to {args.exported} "
        f"in {time.monotonic() - started:.1f} s; open it in Foxglove with the layout deploy/foxglove/laif.json"
    )
    return 0


def frames_main(args: argparse.Namespace) -> int:
    from laif.recording.frames import write_frames

    depth: float | Path | None = None
    if args.depth is not None:
        try:
            depth = float(args.depth)
        except ValueError:
            depth = Path(args.depth)
    count = write_frames(
        args.source,
        args.frames_output,
        args.frames_cell,
        args.camera,
        args.format,
        args.quality,
        args.fps,
        args.max_frames,
        depth,
    )
    print(f"wrote {count} frames to {args.frames_output}")
    return 0
