"""Camera and hand-eye calibration with a ChArUco board (``laif calibrate``).

One module per concept:

- :mod:`.board`: the board (a pydantic model: squares, sizes, dictionary), its image, its corners' 3-D points
  and the detection of its corners in an image;
- :mod:`.render`: synthetic views of the board from known camera poses (tests and a dry check);
- :mod:`.intrinsics`: ``cv2.calibrateCamera`` on a set of views, and the check of a factory calibration;
- :mod:`.hand_eye`: ``cv2.calibrateHandEye`` (AX = XB) with every method, their spread and residuals;
- :mod:`.plan`: the robot poses around the board that a hand-eye calibration moves through;
- :mod:`.pairs`: the recorded (flange pose, image) pairs file, and recording it on a live cell;
- :mod:`.solve`: the hand-eye of a pairs file, its report and the ``[hand_eye]`` section to write;
- :mod:`.live`: the live camera of a perception settings file and the robot moved through the plan;
- :mod:`.bridge`: the robot bridge's settings, nominal mount and kinematics that the plan and the solution use;
- :mod:`.settings_file`: writing one section of a settings TOML file and keeping the rest.

The modules import OpenCV (the ``perception`` extra) at import time; the command line imports them only when
``laif calibrate`` runs.
"""
