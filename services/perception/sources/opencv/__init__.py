"""A webcam through OpenCV (no depth): ``type = "opencv"``."""

from laif.services.perception.sources.opencv.config import OpenCVSourceConfig

__all__ = ["OpenCVSourceConfig"]
