"""A minimal service built on the skeleton, run as a subprocess by the skeleton's tests.

It republishes every valid GroundTruthPoint from ``laif/<cell>/test/in`` on
``laif/<cell>/test/out``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import ClassVar

from laif.common.messages import GroundTruthPoint
from laif.common.service import Service, ServiceSettings, configure_logging, load_settings, run_service


class EchoSettings(ServiceSettings):
    suffix: str = "out"


class EchoService(Service[EchoSettings]):
    name: ClassVar[str] = "echo"
    settings_model = EchoSettings

    def start(self) -> None:
        out = self.bus.publisher(f"laif/{self.settings.cell}/test/{self.settings.suffix}")
        self.bus.subscribe(f"laif/{self.settings.cell}/test/in", GroundTruthPoint, out.put)


if __name__ == "__main__":
    settings = load_settings(EchoSettings, "echo", Path(sys.argv[1]) if len(sys.argv) > 1 else None)
    configure_logging(settings.log_level)
    sys.exit(run_service(EchoService, settings))
