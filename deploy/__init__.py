"""The deployment files (host maps, service settings, Zenoh templates, systemd units), shipped as package data.

``laif demo``, ``laif certs`` and the benchmarks find them here, in the
repository and in an installed package alike.
"""

from pathlib import Path

#: The folder of the deployment files.
DEPLOY = Path(__file__).resolve().parent
