"""How the numba kernels of the safety limits are compiled: the workspace rule here in common/ and the robot
bridge's chain (``laif.services.robot_bridge.safety``) share one compiler configuration and argument type.

Kernels are compiled ``nopython`` with IEEE float semantics as numpy and cached on disk next to their module.
numba's cache keys a kernel on its own file only: a kernel that calls one in another file keeps the cached
code of the callee until its own file changes. After editing a kernel, delete the caches (``*.nbi`` and
``*.nbc`` under ``__pycache__``) or run ``python -m laif.tools.compile_kernels`` on a clean tree.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit
from numba.types import float64
from numpy.typing import ArrayLike

from laif.common.geometry import FloatArray

# Division by zero gives inf/nan as in numpy (numba's default raises), so a
# degenerate input ends in the joint speed clamp's stop instead of an exception.
compiled = njit(cache=True, error_model="numpy")
#: The argument types of the kernels compiled at import: C-contiguous float64 vectors and matrices.
VECTOR = float64[::1]
MATRIX = float64[:, ::1]


def compiled_for(*signatures: tuple) -> Any:
    """Compile at import for exactly these argument types (the functions the robot loop calls).

    A call from the loop then never waits for the compiler, and an argument
    of another type raises ``TypeError`` instead of compiling mid-cycle.
    """
    return njit(list(signatures), cache=True, error_model="numpy")


def as_vector(values: ArrayLike) -> FloatArray:
    """``values`` as a C-contiguous float64 array (no copy if it is one): the argument type of the chain."""
    return np.ascontiguousarray(values, dtype=np.float64)
