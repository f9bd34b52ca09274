"""Safety layer between the commanded camera twist and the joint velocity command.

Every function is pure and cheap enough for the 500 Hz loop. Limits return a
:class:`~laif.common.workspace.Limited` (value, active flag) so the caller can log which one acted.
:func:`limit_command` chains them in the order that matters for safety:

1. :func:`~laif.common.workspace.workspace_limit_twist` removes the Cartesian components that would
   take the camera below the minimum height or out of the box, before IK,
   so the rest of the twist is still followed (the camera slides along the
   boundary); it brakes the approach to a face at a Cartesian deceleration,
   slow enough that a stall of the loop cannot carry the camera through the
   tolerance band, and brings back a camera that ended beyond a face;
2. :func:`singularity_damping` (of :func:`capped_smallest_singular_value`) +
   :func:`damped_least_squares` map the twist to joint velocities, with
   damping only near singularities;
3. :func:`clamp_joint_speed` scales uniformly, keeping the Cartesian direction;
4. :func:`limit_joint_acceleration` bounds the change per cycle;
5. :func:`joint_position_limit` and 6. :func:`workspace_limit_joint_velocity`
   come last so that they win over the acceleration limit: the acceleration
   limit makes the arm keep moving while it slows down (so the camera may
   still head for a face that step 1 already braked for), and only the last
   two see the velocity that is actually sent. Step 6 looks ahead over a
   stall of the loop (up to the command timeout, the arm going on at the sent
   joint velocity along its curved path) plus the braking distance, and
   removes only the camera velocity component that would cross the band; a
   uniform scale puts the result back within the joint speed and position
   limits, which keeps the look-ahead (it only shrinks every term of it).

The acceleration limit scales the change of all joints together, the
"leading axis" semantics of URScript ``speedj``/``stopj``, so a start or a
stop keeps the direction of motion; :func:`ramp_to_rest` is that limit
towards zero.

The functions are compiled with numba as :mod:`laif.common.kernels` says
(``nopython``, IEEE float semantics as numpy, cached on disk). Interpreted,
the chain cost about 50 us per cycle back to back and 100-200 us in the
running loop, mostly numpy's per-call overhead on 6-vectors; compiled, one call of the chain costs about 10 us.
:func:`limit_command` and :func:`limit_joint_velocity` take the
:class:`SafetyLimits` object and run their chain in one compiled call. The
functions the robot loop calls are compiled at import for float64 arrays
(C-contiguous) and floats, so no cycle ever waits for the compiler; the
first import on a machine compiles for about 15 s, later ones load the
cache. The other functions compile on their first call with a new argument
type; they too take float64 arrays, not lists or tuples.

The package holds the limits' settings (:mod:`.limits`), the small linear algebra (:mod:`.linalg`), the
joint-space limits (:mod:`.joints`), the workspace look-ahead of step 6 (:mod:`.prediction`) and the chain
(:mod:`.chain`); the workspace rule of step 1 is common's (:mod:`laif.common.workspace`), shared with the
offline simulation.
"""

from laif.services.robot_bridge.safety.chain import (
    JOINT_LIMIT_NAMES,
    LIMIT_NAMES,
    Command,
    brake_command,
    limit_command,
    limit_joint_velocity,
)
from laif.services.robot_bridge.safety.joints import (
    ACCELERATION_TOLERANCE,
    clamp_joint_speed,
    joint_position_limit,
    limit_joint_acceleration,
    ramp_to_rest,
)
from laif.services.robot_bridge.safety.limits import LimitArrays, SafetyLimits
from laif.services.robot_bridge.safety.linalg import (
    capped_smallest_singular_value,
    damped_least_squares,
    singularity_damping,
)
from laif.services.robot_bridge.safety.prediction import (
    PATH_ORDER,
    camera_path_derivatives,
    outward_speed_limit,
    workspace_limit_joint_velocity,
)

__all__ = [
    "ACCELERATION_TOLERANCE",
    "JOINT_LIMIT_NAMES",
    "LIMIT_NAMES",
    "PATH_ORDER",
    "Command",
    "LimitArrays",
    "SafetyLimits",
    "brake_command",
    "camera_path_derivatives",
    "capped_smallest_singular_value",
    "clamp_joint_speed",
    "damped_least_squares",
    "joint_position_limit",
    "limit_command",
    "limit_joint_acceleration",
    "limit_joint_velocity",
    "outward_speed_limit",
    "ramp_to_rest",
    "singularity_damping",
    "workspace_limit_joint_velocity",
]
