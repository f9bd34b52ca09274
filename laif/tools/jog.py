"""``laif operator jog``: move the camera from the keyboard, through the robot's twist path and safety chain.

Keys (camera frame: x right, y down, z along the optical axis)::

    w / s   forward / back (z)        i / k   tilt down / up (about x)
    a / d   left / right (x)          j / l   pan left / right (about y)
    r / f   up / down (y)             u / o   roll (about z)
    + / -   faster / slower           space   stop        q, Esc, Ctrl-C   quit

Dead-man: a key moves the camera for ``DEAD_MAN_S`` (0.1 s) only, so holding it
down (the terminal's key repeat) keeps it moving and letting go stops it. The
twist goes to the robot bridge on ``robot/cmd/jog`` (world frame, rotated from
the camera frame with the newest robot state), where it takes precedence
over the viewpoint's twists while fresh; the bridge applies the same limits
(speed, workspace, minimum height) as to the viewpoint. Leaving the jog
publishes a zero twist.
"""

from __future__ import annotations

import os
import select
import sys
import termios
import time
import tty
from collections.abc import Callable
from typing import TextIO

import numpy as np

from laif.client.operator import OperatorClient, OperatorError
from laif.common import keys
from laif.common.geometry import FloatArray, quat_wxyz_to_matrix
from laif.common.messages import CameraTwistCommand

DEAD_MAN_S = 0.1
PUBLISH_PERIOD_S = 0.02
ANGULAR_PER_LINEAR = 4.0  # rad/s of rotation per m/s of translation at the same key speed (0.02 m/s -> 0.08 rad/s)
MAX_SPEED_M_S = 0.25
# key -> (linear, angular) unit directions in the camera frame
KEYS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "w": ((0, 0, 1), (0, 0, 0)),
    "s": ((0, 0, -1), (0, 0, 0)),
    "d": ((1, 0, 0), (0, 0, 0)),
    "a": ((-1, 0, 0), (0, 0, 0)),
    "f": ((0, 1, 0), (0, 0, 0)),
    "r": ((0, -1, 0), (0, 0, 0)),
    "k": ((0, 0, 0), (1, 0, 0)),
    "i": ((0, 0, 0), (-1, 0, 0)),
    "l": ((0, 0, 0), (0, 1, 0)),
    "j": ((0, 0, 0), (0, -1, 0)),
    "o": ((0, 0, 0), (0, 0, 1)),
    "u": ((0, 0, 0), (0, 0, -1)),
}
QUIT = {"q", "\x1b", "\x03"}


def camera_twist(key: str, speed_m_s: float) -> tuple[FloatArray, FloatArray]:
    """The camera-frame (linear (3,), angular (3,)) twist of a jog key at ``speed_m_s``."""
    linear, angular = KEYS[key]
    return np.array(linear, dtype=float) * speed_m_s, np.array(angular, dtype=float) * speed_m_s * ANGULAR_PER_LINEAR


def world_twist(linear: FloatArray, angular: FloatArray, camera_quat_wxyz: FloatArray) -> tuple[FloatArray, FloatArray]:
    """A camera-frame twist in the world (base) frame, from the camera's orientation (4,)."""
    rotation = quat_wxyz_to_matrix(np.asarray(camera_quat_wxyz, dtype=float))
    return rotation @ linear, rotation @ angular


def jog(
    client: OperatorClient, speed_m_s: float, stdin: TextIO | None = None, clock: Callable[[], float] = time.monotonic
) -> int:
    """Run the interactive jog until the operator quits (see the module docstring)."""
    stream = stdin or sys.stdin
    if not stream.isatty():
        raise OperatorError("robot-bridge", keys.JOG.key(client.cell), "jog needs an interactive terminal")
    publisher = client.bus.publisher(keys.JOG.key(client.cell))
    descriptor = stream.fileno()
    saved = termios.tcgetattr(descriptor)
    speed = min(max(speed_m_s, 0.001), MAX_SPEED_M_S)
    twist = (np.zeros(3), np.zeros(3))
    until = 0.0
    status = ""

    def show(text: str) -> None:
        nonlocal status
        if text != status:
            sys.stdout.write("\r\x1b[K" + text)
            sys.stdout.flush()
            status = text

    try:
        tty.setcbreak(descriptor)
        sys.stdout.write(__doc__.split("Keys", 1)[1].split("Dead-man", 1)[0].strip("\n :") + "\n")
        while True:
            ready, _, _ = select.select([descriptor], [], [], PUBLISH_PERIOD_S)
            now = clock()
            if ready:
                key = os.read(descriptor, 1).decode(errors="ignore").lower()
                if key in QUIT:
                    break
                if key in KEYS:
                    twist, until = camera_twist(key, speed), now + DEAD_MAN_S
                elif key in "+=":
                    speed = min(speed * 1.5, MAX_SPEED_M_S)
                elif key == "-":
                    speed = max(speed / 1.5, 0.001)
                elif key == " ":
                    until = 0.0
            state = client.latest_state()
            moving = now < until and state is not None
            linear, angular = (
                world_twist(*twist, np.array(state.camera_quat_wxyz))  # type: ignore[union-attr]
                if moving
                else (
                    np.zeros(3),
                    np.zeros(3),
                )
            )
            publisher.put(
                CameraTwistCommand(
                    stamp_ns=time.time_ns(),
                    frame_id="base",
                    linear_m_s=tuple(linear.tolist()),  # type: ignore[arg-type]
                    angular_rad_s=tuple(angular.tolist()),  # type: ignore[arg-type]
                )
            )
            where = (
                "no robot state"
                if state is None
                else "camera at " + " ".join(f"{x:+.3f}" for x in state.camera_position_m) + f" m, {state.mode}"
            )
            show(f"speed {speed:.3f} m/s  {'MOVING' if moving else 'still '}  {where}")
    finally:
        publisher.put(
            CameraTwistCommand(
                stamp_ns=time.time_ns(), frame_id="base", linear_m_s=(0.0, 0.0, 0.0), angular_rad_s=(0.0, 0.0, 0.0)
            )
        )
        termios.tcsetattr(descriptor, termios.TCSADRAIN, saved)
        sys.stdout.write("\n")
    return 0
