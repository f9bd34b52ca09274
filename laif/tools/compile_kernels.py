"""Compile the numba kernels once after an install (``python -m laif.tools.compile_kernels``), so that no
service's first start pays for it: the robot loop's safety functions (compiled at import) and fusion's phase
filter and smoother (compiled at first use)."""

from __future__ import annotations


def main() -> None:
    import laif.services.robot_bridge.safety  # noqa: F401  (compiles at import)
    from laif.common.repetition import compile_alignment
    from laif.services.fusion.settings import FusionSettings

    compile_alignment(FusionSettings())


if __name__ == "__main__":
    main()
