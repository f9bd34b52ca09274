"""``laif perception``: run the perception service, or ``detect`` on files without Zenoh.

    laif perception --config FILE.toml
    laif perception detect PATH [--depth VALUE_OR_PATH] [--json] [--annotate OUT] [--config FILE.toml]

``detect`` runs the same :class:`~laif.services.perception.pipeline.FramePipeline`
as the service (fingertip and occluder stages, the occluders on every frame)
on an image, an image folder or a video file and prints one line per frame.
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
from laif.services.perception.sources import Frame, SourceContext, VideoSourceConfig
from laif.services.perception.sources.video.source import IMAGE_SUFFIXES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=None, help="settings TOML (environment overrides apply)")
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    detect = sub.add_parser("detect", help="fingertip and occluders on an image, image folder or video (no Zenoh)")
    detect.add_argument("path", type=Path, help="image, folder of images, or video file")
    detect.add_argument("--depth", default=None,
                        help="constant depth in metres, or a 16-bit depth image (mm) / folder aligned to the frames")
    detect.add_argument("--json", action="store_true", help="one JSON object per frame")
    detect.add_argument("--annotate", type=Path, default=None, metavar="OUT",
                        help="write annotated frames (an image file for one image input, else a folder)")
    detect.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    detect.add_argument("--config", dest="detect_config", type=Path, default=None,
                        help="settings TOML for the hand, occluder and depth settings")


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
        "boxes": [{"class": b.class_name, "score": round(b.score, 4), "depth_m": b.depth_m,
                   "xyxy_px": [round(c, 2) for c in (b.x_min_px, b.y_min_px, b.x_max_px, b.y_max_px)]}
                  for b in obs.occluder_boxes],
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
        text = (f"{head}: fingertip {vec(record['pixel_raw_px'], 1)} px (undistorted {vec(record['pixel_uv_px'], 1)}, "
                f"normalised {vec(record['normalised_xy'], 4)}) {record['handedness'] or '?'} "
                f"score {record['score']:.3f}, depth {depth}, point {point}, occluded {record['occluded']}")
    boxes = ", ".join(f"{b['class']} {b['score']:.2f} {vec(b['xyxy_px'], 0)}"
                      + (f" at {b['depth_m']:.2f} m" if b["depth_m"] is not None else "") for b in record["boxes"])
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
    path: Path = args.path
    single_image = path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES
    video = path.is_file() and not single_image
    source = VideoSourceConfig(path=path, depth=depth_argument(args.depth)).create()
    pipeline = FramePipeline.create(settings.camera, settings.optical_frame, settings.hand, settings.occluders,
                                    settings.depth, background_occluders=False,
                                    running_mode="video" if video else "image")
    if args.annotate is not None and not (single_image and args.annotate.suffix.lower() in IMAGE_SUFFIXES):
        args.annotate.mkdir(parents=True, exist_ok=True)
    try:
        source.connect(SourceContext(camera=settings.camera, intrinsics=settings.intrinsics,
                                     scale_intrinsics=settings.scale_intrinsics))
        with contextlib.closing(source.frames(threading.Event())) as frames:
            for count, frame in enumerate(frames, start=1):
                result = pipeline.process(frame)
                record = frame_record(frame, result)
                print(json.dumps(record) if args.json else format_record(record), flush=True)
                if args.annotate is not None:
                    write_annotation(annotation_path(args.annotate, frame, single_image, video), frame, result)
                if args.max_frames is not None and count >= args.max_frames:
                    break
    finally:
        source.disconnect()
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
    parser = argparse.ArgumentParser(prog="python -m laif.services.perception.main",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    try:
        sys.exit(main(parser.parse_args()))
    except LaifError as error:
        print(f"laif perception: error: {error}", file=sys.stderr)
        sys.exit(1)
