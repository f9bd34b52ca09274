"""Joint-space point-to-point moves: a quintic time scaling sized by the speed and acceleration limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray

#: Peak of ds/dtau of the quintic s = 10 tau^3 - 15 tau^4 + 6 tau^5 (at tau = 1/2).
QUINTIC_PEAK_SPEED = 1.875
#: Peak of |d^2s/dtau^2| of the same quintic (at tau = 1/2 -+ sqrt(3)/6).
QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)


@dataclass(frozen=True)
class JointMove:
    """A rest-to-rest joint move with zero velocity and acceleration at both ends.

    Every joint follows ``start + (goal - start) s(t / duration)`` with the
    quintic ``s``, so all joints start and stop together and stay on the
    straight joint-space segment (inside any box of joint limits that holds
    both ends).

    Attributes
    ----------
    start, goal : (6,) array
        Joint positions, rad.
    duration : float
        s, >= 0.
    """

    start: FloatArray
    goal: FloatArray
    duration: float

    def sample(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Reference position (6,) and velocity (6,) at time ``t`` since the start of the move."""
        if self.duration <= 0.0 or t >= self.duration:
            return self.goal, np.zeros_like(self.goal)
        tau = max(t, 0.0) / self.duration
        s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
        ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / self.duration
        delta = self.goal - self.start
        return self.start + s * delta, ds * delta


def plan_joint_move(start: ArrayLike, goal: ArrayLike, speed: float, acceleration: float) -> JointMove:
    """The shortest quintic move whose leading joint stays within ``speed`` and ``acceleration``.

    Parameters
    ----------
    start, goal : (6,) array
        Joint positions, rad.
    speed : float
        Peak joint speed, rad/s, > 0.
    acceleration : float
        Peak joint acceleration, rad/s^2, > 0.

    Returns
    -------
    JointMove
    """
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    distance = float(np.max(np.abs(goal - start)))
    duration = max(
        QUINTIC_PEAK_SPEED * distance / speed,
        math.sqrt(QUINTIC_PEAK_ACCELERATION * distance / acceleration),
    )
    return JointMove(start, goal, duration)
