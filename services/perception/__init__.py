"""Perception service: camera frames in, index-fingertip observations (camera frame) out.

Layout:

- :mod:`.sources`: camera backends chosen by the ``source.type`` setting
  (``sim``, ``video``, ``opencv``, ``realsense``, ``zed``, ``mcap``), one
  folder each with its configuration and implementation;
- :mod:`.hands` (MediaPipe HandLandmarker), :mod:`.occluders` (YOLO and
  its schedule of full-frame and crop passes; :mod:`.detections` the boxes,
  windows and how a crop's boxes join the full frame's; :mod:`.yolo_litert`
  the shipped ``.tflite`` resized for each pass), :mod:`.depth` (robust
  depth window), :mod:`.camera` (intrinsics, undistortion, back-projection);
- :mod:`.pipeline`: :class:`~.pipeline.FramePipeline`, the per-frame
  processing shared by the service and ``laif perception detect``;
- :mod:`.service` and :mod:`.main`: the Zenoh service and the command line.

Nothing here imports MediaPipe, ultralytics or OpenCV until a backend that
needs them is chosen, so the simulated camera runs on the base install.
"""
