"""A short history of timestamped camera poses, interpolated at any capture time.

Observations are fused with the camera pose at the time the frame was
captured, not the latest pose: the robot keeps moving while the detector runs
(about 70 ms per frame in the paper). Positions are interpolated linearly and
orientations along the shortest rotation between the two neighbouring samples.
"""

from __future__ import annotations

import bisect
import threading
from collections import deque

import numpy as np

from laif.common.geometry import FloatArray, quat_wxyz_to_matrix, so3_exp, so3_log


class PoseHistory:
    """Thread-safe ring buffer of ``(stamp_ns, position (3,), rotation (3, 3))``.

    Parameters
    ----------
    capacity : number of poses kept (at 500 Hz, 2000 poses are 4 s).
    max_extrapolation_ns : a query this far past the newest pose (or before
        the oldest) still returns the nearest pose; further away it returns
        ``None`` (the pose is unknown).
    """

    def __init__(self, capacity: int = 2000, max_extrapolation_ns: int = 20_000_000) -> None:
        self._stamps: deque[int] = deque(maxlen=capacity)
        self._positions: deque[FloatArray] = deque(maxlen=capacity)
        self._rotations: deque[FloatArray] = deque(maxlen=capacity)
        self._max_extrapolation_ns = max_extrapolation_ns
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, position: FloatArray, quat_wxyz: FloatArray) -> None:
        """Append a pose; poses older than the newest one are ignored (out-of-order delivery)."""
        self.add_rotation(stamp_ns, position, quat_wxyz_to_matrix(np.asarray(quat_wxyz, dtype=float)))

    def add_rotation(self, stamp_ns: int, position: FloatArray, rotation: FloatArray) -> None:
        """:meth:`add` with the orientation as a (3, 3) rotation matrix."""
        with self._lock:
            if self._stamps and stamp_ns <= self._stamps[-1]:
                return
            self._stamps.append(stamp_ns)
            self._positions.append(np.asarray(position, dtype=float))
            self._rotations.append(np.asarray(rotation, dtype=float))

    def newest_stamp_ns(self) -> int | None:
        with self._lock:
            return self._stamps[-1] if self._stamps else None

    def at(self, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        """World-frame camera ``(position (3,), rotation (3, 3))`` at ``stamp_ns``, or None if unknown."""
        with self._lock:
            if not self._stamps:
                return None
            stamps = self._stamps
            if stamp_ns >= stamps[-1]:
                if stamp_ns - stamps[-1] > self._max_extrapolation_ns:
                    return None
                return self._positions[-1].copy(), self._rotations[-1].copy()
            if stamp_ns <= stamps[0]:
                if stamps[0] - stamp_ns > self._max_extrapolation_ns:
                    return None
                return self._positions[0].copy(), self._rotations[0].copy()
            upper = bisect.bisect_right(stamps, stamp_ns)
            t0, t1 = stamps[upper - 1], stamps[upper]
            p0, p1 = self._positions[upper - 1], self._positions[upper]
            r0, r1 = self._rotations[upper - 1], self._rotations[upper]
        fraction = (stamp_ns - t0) / (t1 - t0)
        position = p0 + fraction * (p1 - p0)
        rotation = so3_exp(fraction * so3_log(r1 @ r0.T)) @ r0
        return position, rotation
