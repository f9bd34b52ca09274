"""``laif perception``: run the perception service, or ``detect`` on files or a live camera without Zenoh.

    laif perception --config FILE.toml
    laif perception detect PATH [--depth VALUE_OR_PATH] [--json] [--annotate OUT] [--config FILE.toml]
    laif perception detect --source zed[:SERIAL|:FILE.svo]|realsense[:SERIAL]|opencv:DEVICE [--frames N] ...

``detect`` runs the same :class:`~laif.services.perception.pipeline.FramePipeline`
as the service (fingertip and occluder stages, the occluders on every frame)
on an image, an image folder, a video file or a live camera and prints one
line per frame; for a camera it first prints the intrinsics it uses (and
again whenever they change). A camera's other settings come from the
``[source]`` section of the settings when it is of that type.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
from pathlib import Path
from typing import Any

from laif.common.errors import LaifError
from laif.common.service import configure_logging, load_settings, run_service
from laif.services.perception.pipeline import FramePipeline, FrameResult
from laif.services.perception.settings import PerceptionSettings
from laif.services.perception.sources import (
    Frame,
    OpenCVSourceConfig,
    RealSenseSourceConfig,
    SourceContext,
    VideoSourceConfig,
    ZedSourceConfig,
)
from laif.services.perception.sources.video.source import IMAGE_SUFFIXES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="settings TOML (environment overrides apply)")
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    detect = sub.add_parser(
        "detect", help="fingertip and occluders on an image, image folder, video or live camera (no Zenoh)"
    )
    what = detect.add_mutually_exclusive_group(required=True)
    what.add_argument("path", type=Path, nargs="?", help="image, folder of images, or video file")
    what.add_argument(
        "--source",
        type=live_source_argument,
        default=None,
        metavar="NAME[:ARG]",
        help="a live camera: zed[:SERIAL|:FILE.svo], realsense[:SERIAL] or opencv:DEVICE "
        "(index or URL); prints its intrinsics first",
    )
    detect.add_argument(
        "--depth",
        default=None,
        help="constant depth in metres, or a 16-bit depth image (mm) / folder aligned to the frames",
    )
    detect.add_argument("--json", action="store_true", help="one JSON object per frame")
    detect.add_argument(
        "--annotate",
        type=Path,
        default=None,
        metavar="OUT",
        help="write annotated frames (an image file for one image input, else a folder)",
    )
    detect.add_argument(
        "--frames",
        "--max-frames",
        dest="max_frames",
        type=positive_int,
        default=None,
        metavar="N",
        help="stop after N frames (default: all of a file; a camera until Ctrl-C)",
    )
    detect.add_argument(
        "--config",
        dest="detect_config",
        type=Path,
        default=None,
        help="settings TOML for the hand, occluder and depth settings",
    )


#: The live cameras ``detect --source`` opens by name.
LIVE_SOURCES = ("zed", "realsense", "opencv")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def live_source_argument(text: str) -> tuple[str, str]:
    """``--source NAME[:ARG]`` -> (name, arg); a usage error for an unknown name."""
    name, _, arg = text.partition(":")
    if name not in LIVE_SOURCES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: not a live camera (zed[:SERIAL|:FILE.svo], realsense[:SERIAL], opencv:DEVICE)"
        )
    if name == "opencv" and not arg:
        arg = "0"
    return name, arg


def live_source_config(name: str, arg: str, settings: PerceptionSettings) -> Any:
    """The source config of ``--source NAME:ARG``: the settings' ``[source]`` when it is of that type (else the
    type's defaults), with ARG as its serial, SVO file or device."""
    configs = {"zed": ZedSourceConfig, "realsense": RealSenseSourceConfig, "opencv": OpenCVSourceConfig}
    config = settings.source if settings.source.type == name else configs[name]()
    if not arg:
        return config
    if name == "zed":
        update: dict[str, Any] = (
            {"serial": int(arg), "svo_path": None} if arg.isdigit() else {"svo_path": Path(arg), "serial": None}
        )
    elif name == "realsense":
        update = {"serial": arg}
    else:
        update = {"device": int(arg) if arg.isdigit() else arg}
    return config.model_copy(update=update)


def intrinsics_record(frame: Frame) -> dict[str, Any]:
    """What ``detect --source`` prints of the intrinsics the frames carry."""
    return {"source": frame.source_name, "intrinsics": frame.intrinsics.model_dump(mode="json")}


def format_intrinsics(record: dict[str, Any]) -> str:
    i = record["intrinsics"]
    distortion = ", ".join(f"{k:.6g}" for k in i["distortion_k1_k2_p1_p2_k3"])
    return (
        f"intrinsics ({record['source']}): {i['width_px']}x{i['height_px']} px, fx {i['fx_px']:.3f} "
        f"fy {i['fy_px']:.3f} cx {i['cx_px']:.3f} cy {i['cy_px']:.3f}, distortion k1 k2 p1 p2 k3 ({distortion})"
    )


def depth_argument(value: str | None) -> float | Path | None:
    if value is None:
        return None
    try:
        return float(value)
    except ValueError:
        return Path(value)


def frame_record(frame: Frame, result: FrameResult) -> dict[str, Any]:
    """What ``detect`` prints for one frame."""
    obs = result.observation
    chosen = result.chosen
    return {
        "frame": frame.index,
        "source": frame.source_name,
        "hand_detected": obs.hand_detected,
        "pixel_raw_px": list(result.raw_pixel_px) if result.raw_pixel_px is not None else None,
        "pixel_uv_px": list(obs.pixel_uv_px) if obs.pixel_uv_px is not None else None,
        "normalised_xy": list(chosen.normalised) if chosen is not None else None,
        "handedness": obs.handedness,
        "score": obs.hand_score if obs.hand_detected else None,
        "hands_seen": len(result.hands),
        "depth_m": obs.depth_m,
        "point_camera_m": list(obs.point_camera_m) if obs.point_camera_m is not None else None,
        "ray_camera": list(obs.ray_camera) if obs.ray_camera is not None else None,
        "occluded": obs.occluded,
        "boxes": [
            {
                "class": b.class_name,
                "score": round(b.score, 4),
                "depth_m": b.depth_m,
                "xyxy_px": [round(c, 2) for c in (b.x_min_px, b.y_min_px, b.x_max_px, b.y_max_px)],
            }
            for b in obs.occluder_boxes
        ],
    }


def format_record(record: dict[str, Any]) -> str:
    def vec(values: list[float] | None, digits: int) -> str:
        return "-" if values is None else "(" + ", ".join(f"{v:.{digits}f}" for v in values) + ")"

    head = f"frame {record['frame']}"
    if not record["hand_detected"]:
        text = f"{head}: no hand"
    else:
        depth = f"{record['depth_m']:.3f} m" if record["depth_m"] is not None else "missing"
        point = f"{vec(record['point_camera_m'], 3)} m" if record["point_camera_m"] is not None else "none"
        text = (
            f"{head}: fingertip {vec(record['pixel_raw_px'], 1)} px (undistorted {vec(record['pixel_uv_px'], 1)}, "
            f"normalised {vec(record['normalised_xy'], 4)}) {record['handedness'] or '?'} "
            f"score {record['score']:.3f}, depth {depth}, point {point}, occluded {record['occluded']}"
        )
    boxes = ", ".join(
        f"{b['class']} {b['score']:.2f} {vec(b['xyxy_px'], 0)}"
        + (f" at {b['depth_m']:.2f} m" if b["depth_m"] is not None else "")
        for b in record["boxes"]
    )
    return text + (f"; boxes: {boxes}" if boxes else "; no boxes")


def annotation_path(out: Path, frame: Frame, single_image: bool, video: bool) -> Path:
    """Where ``--annotate OUT`` writes a frame: OUT itself for one image named like an image, else OUT/<name>.jpg."""
    if single_image and out.suffix.lower() in IMAGE_SUFFIXES:
        return out
    return out / (f"frame_{frame.index:05d}.jpg" if video else f"{Path(frame.source_name).stem}.jpg")


def write_annotation(target: Path, frame: Frame, result: FrameResult) -> None:
    import cv2

    from laif.services.perception.preview import annotate

    if not cv2.imwrite(str(target), annotate(frame, result)):
        raise LaifError(f"--annotate: cannot write {target}")


def detect(args: argparse.Namespace) -> int:
    settings = load_settings(PerceptionSettings, "perception", args.detect_config or args.config)
    configure_logging("WARNING")
    live = args.source is not None
    path: Path | None = args.path
    single_image = not live and path is not None and path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES
    video = live or (path is not None and path.is_file() and not single_image)
    if live:
        if args.depth is not None:
            raise LaifError("--depth: only for files (a camera has its own depth, or none)")
        source = live_source_config(*args.source, settings).create()
    else:
        source = VideoSourceConfig(path=path, depth=depth_argument(args.depth)).create()
    if args.annotate is not None and not (single_image and args.annotate.suffix.lower() in IMAGE_SUFFIXES):
        args.annotate.mkdir(parents=True, exist_ok=True)
    pipeline: FramePipeline | None = None
    try:
        # The camera first: a camera that cannot be opened is reported before the models load.
        try:
            source.connect(
                SourceContext(
                    camera=settings.camera, intrinsics=settings.intrinsics, scale_intrinsics=settings.scale_intrinsics
                )
            )
        except LaifError as exc:
            if not live:
                raise
            name, arg = args.source
            raise LaifError(f"--source {name}{':' + arg if arg else ''}: {exc}") from None
        pipeline = FramePipeline.create(
            settings.camera,
            settings.optical_frame,
            settings.hand,
            settings.occluders,
            settings.depth,
            background_occluders=False,
            running_mode="video" if video else "image",
        )
        printed = None
        with contextlib.closing(source.frames(threading.Event())) as frames:
            for count, frame in enumerate(frames, start=1):
                if live and frame.intrinsics != printed:  # the intrinsics the pipeline uses, before its results
                    printed = frame.intrinsics
                    record = intrinsics_record(frame)
                    print(json.dumps(record) if args.json else format_intrinsics(record), flush=True)
                result = pipeline.process(frame)
                record = frame_record(frame, result)
                print(json.dumps(record) if args.json else format_record(record), flush=True)
                if args.annotate is not None:
                    write_annotation(annotation_path(args.annotate, frame, single_image, video), frame, result)
                if args.max_frames is not None and count >= args.max_frames:
                    break
    finally:
        source.disconnect()
        if pipeline is not None:
            pipeline.close()
    return 0


def main(args: argparse.Namespace) -> int:
    if args.action == "detect":
        return detect(args)
    from laif.services.perception.service import PerceptionService

    settings = load_settings(PerceptionSettings, "perception", args.config)
    configure_logging(settings.log_level)
    return run_service(PerceptionService, settings)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        prog="python -m laif.services.perception.main", description=__doc__.splitlines()[0]
    )
    add_arguments(parser)
    try:
        sys.exit(main(parser.parse_args()))
    except LaifError as error:
        print(f"laif perception: error: {error}", file=sys.stderr)
        sys.exit(1)
