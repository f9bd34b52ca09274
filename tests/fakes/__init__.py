"""Fakes of the hardware SDKs the product talks to, for the tests (the wheel carries none of them).

- :mod:`fakes.zed`: ``pyzed.sl`` (the ZED SDK) backed by one simulated camera.
- :mod:`fakes.realsense`: ``pyrealsense2`` backed by one simulated D400 camera.
- :mod:`fakes.opencv`: ``cv2.VideoCapture`` for webcams.
- :mod:`fakes.scripted`: what the camera fakes share: a scripted scene and the test's side of one camera.
- :mod:`fakes.ur_rtde`: a UR controller behind the two RTDE interfaces; as a module, the bridge service on it.
"""
