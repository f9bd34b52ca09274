"""System tier: launched processes.

Services and commands as processes (``laif ...``, signals, exit codes), the launcher, the demo, tmux, the
official TypeScript clients (node), the lab's network namespaces, systemd-analyze, an install from the wheel,
the import contracts. Mirrors the source tree: ``system/laif/tools/test_launch.py`` tests ``laif launch``.
"""
