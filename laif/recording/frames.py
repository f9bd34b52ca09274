"""Camera frames as a recording: what the perception ``mcap`` source replays through MediaPipe/YOLO.

The pipeline does not publish raw camera frames (only the optional annotated
preview, ``.../perception/<camera>/preview``: downscaled, with boxes and
landmarks drawn -- for looking at, not for detecting again). Frames to
re-run perception on are written as Foxglove ``CompressedImage``-shaped
messages (:class:`~laif.common.messages.CompressedImage`, schema
``foxglove.CompressedImage``) on

- ``laif/<cell>/perception/<camera>/image``: the colour frames (JPEG or PNG;
  PNG is lossless, so detections on the replay equal those on the source);
- ``laif/<cell>/perception/<camera>/depth``: optional aligned depth, 16-bit
  PNG in millimetres (0 = no depth).

``laif record frames VIDEO -o frames.mcap`` writes them from a video file, an
image or an image folder (the ``video`` source's inputs, with its depth
options); a camera node that publishes on these keys is recorded by
``laif record`` like any other key (raw, as the keys are not in the registry).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import IO, Literal

import numpy as np

from laif.common.messages import CompressedImage
from laif.common.recording.errors import RecordingError
from laif.common.recording.writer import RecordingWriter

IMAGE_SUFFIX = "image"
DEPTH_SUFFIX = "depth"


def frame_topic(cell: str, camera: str, suffix: str = IMAGE_SUFFIX) -> str:
    return f"laif/{cell}/perception/{camera}/{suffix}"


def write_frames(
    source: str | Path,
    output: str | Path | IO[bytes],
    cell: str = "sim",
    camera: str = "cam0",
    image_format: Literal["jpeg", "png"] = "png",
    quality: int = 90,
    fps: float | None = None,
    max_frames: int | None = None,
    depth: float | Path | None = None,
    start_ns: int | None = None,
) -> int:
    """Write the frames of a video/image/folder as a recording; returns the number of frames written.

    Frame *i* is stamped ``start_ns + i / fps`` (``fps``: the video's rate unless given).
    """
    import cv2

    from laif.services.perception.sources.base import SourceContext
    from laif.services.perception.sources.video.config import VideoSourceConfig

    if image_format not in ("jpeg", "png"):
        raise RecordingError(f"image format {image_format!r}: use jpeg or png")
    video = VideoSourceConfig(path=Path(source), depth=depth, fps=fps, prefetch=0).create()
    video.connect(SourceContext(camera=camera, cell=cell))
    start = time.time_ns() if start_ns is None else start_ns
    period_ns = 1e9 / video.fps  # type: ignore[attr-defined]
    image_key, depth_key = frame_topic(cell, camera), frame_topic(cell, camera, DEPTH_SUFFIX)
    written = 0
    stop = threading.Event()
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if image_format == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    try:
        with RecordingWriter(output) as writer:
            writer.add_metadata(
                "laif.recording",
                {"software": "laif", "cell": cell, "kind": "camera frames", "source": str(source), "camera": camera},
            )
            for frame in video.frames(stop):
                if max_frames is not None and written >= max_frames:
                    break
                assert frame.bgr is not None
                stamp = start + int(round(written * period_ns))
                ok, data = cv2.imencode(".jpg" if image_format == "jpeg" else ".png", frame.bgr, params)
                if not ok:
                    raise RecordingError(f"cannot encode frame {written} of {source} as {image_format}")
                writer.write_message(
                    image_key,
                    CompressedImage.from_bytes(stamp, data.tobytes(), image_format, f"{camera}_optical", camera),
                    stamp,
                )
                if frame.depth_m is not None:
                    millimetres = np.nan_to_num(frame.depth_m * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
                    raw = np.clip(np.round(millimetres), 0, 65535).astype(np.uint16)
                    ok, png = cv2.imencode(".png", raw)
                    if not ok:
                        raise RecordingError(f"cannot encode the depth of frame {written}")
                    writer.write_message(
                        depth_key,
                        CompressedImage.from_bytes(stamp, png.tobytes(), "png", f"{camera}_optical", camera),
                        stamp,
                    )
                written += 1
    finally:
        video.disconnect()
    return written
