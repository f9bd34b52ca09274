"""Compile the numba kernels once after an install (``python -m laif.tools.compile_kernels``), so that no
service's first start pays for it: the robot loop's safety functions (compiled at import) and fusion's phase
filter and smoother (compiled at first use).

The two sets share no code: each compiles in a process of its own, side by side (on two cores, in the time of
the longer one; numba caches each next to its source, where every later process loads it from)."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor


def compile_safety() -> None:
    import laif.services.robot_bridge.safety  # noqa: F401  (compiles at import)


def compile_phase_filter() -> None:
    from laif.common.repetition import compile_alignment
    from laif.services.fusion.settings import FusionSettings

    compile_alignment(FusionSettings())


def main() -> None:
    with ProcessPoolExecutor(max_workers=2) as pool:
        for compiled in [pool.submit(compile_safety), pool.submit(compile_phase_filter)]:
            compiled.result()  # a compile error raises here


if __name__ == "__main__":
    main()
