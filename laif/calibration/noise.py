"""The camera's noise identified on a live cell, as a lab does it: a fingertip held still in view.

The observations of one camera are collected for a few seconds (the robot and
the fingertip still) and :func:`laif.common.noise.identify_camera_noise` says
what the camera and its detector's noise is. ``laif calibrate noise`` writes it
into perception's settings (``[noise]``), so that every observation carries it
and fusion, its phase filter and the viewpoint use it; the demo identifies the
simulated camera's noise the same way.
"""

from __future__ import annotations

import threading
import time

from laif.common import keys
from laif.common.bus import Bus
from laif.common.messages import FingertipObservation
from laif.common.noise import NoiseIdentification, identify_camera_noise


def still_fingertip(bus: Bus, camera: str, seconds: float) -> list[FingertipObservation]:
    """The observations ``camera`` publishes on ``bus``'s cell over ``seconds`` (from now)."""
    observations: list[FingertipObservation] = []
    lock = threading.Lock()
    collecting = True

    def keep(observation: FingertipObservation) -> None:
        with lock:
            if collecting:
                observations.append(observation)

    # The subscription lives as long as the bus; it keeps nothing after the window.
    bus.subscribe(keys.FINGERTIP.key(bus.cell, camera=camera), FingertipObservation, keep)
    time.sleep(seconds)
    with lock:
        collecting = False
        return list(observations)


def identify_on_cell(bus: Bus, camera: str, seconds: float) -> NoiseIdentification:
    """The noise of ``camera`` from ``seconds`` of a fingertip held still in its view.

    Raises
    ------
    laif.common.noise.NoiseIdentificationError
        Too few frames of the fingertip or of its depth, or a hand that moved.
    """
    return identify_camera_noise(still_fingertip(bus, camera, seconds))
