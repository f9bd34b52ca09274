"""The running-repetition marker: a file in the model store that outlives a fusion process that dies.

While a repetition runs, or trained models wait for the store, the fusion
service keeps ``.running-<skill>.json`` in the store directory up to date:
the running repetition, its start and the repetitions whose models are not
written yet. The next process of the skill reads it at its start and reports
those repetitions aborted (:meth:`FusionService._recover_interrupted
<laif.services.fusion.service.FusionService._recover_interrupted>`).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any


class RunningMarker:
    """The marker file of ``skill`` in the store at ``store_dir``; failures to write or remove it are logged."""

    def __init__(self, store_dir: Path, skill: str, logger: logging.Logger) -> None:
        self.path = Path(store_dir) / f".running-{skill}.json"
        self.skill = skill
        self.logger = logger

    def read(self) -> dict[str, Any] | None:
        """The marker's fields (none if it is not a JSON object); ``None`` if there is no marker (an unreadable
        one is logged and removed)."""
        try:
            marker = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            self.logger.error("unreadable running-repetition marker %s (%s): removing it", self.path, exc)
            self.clear()
            return None
        return marker if isinstance(marker, dict) else {}

    def write(self, repetition: int | None, start_ns: int | None, unstored: list[int]) -> None:
        """Note the running repetition (``None``: none) and the unstored models, atomically."""
        temp = self.path.with_name(self.path.name + f".{os.getpid()}.tmp")
        try:
            temp.write_text(
                json.dumps(
                    {
                        "skill": self.skill,
                        "repetition": repetition,
                        "start_ns": start_ns,
                        "unstored": unstored,
                        "pid": os.getpid(),
                    }
                )
            )
            os.replace(temp, self.path)
        except OSError as exc:
            self.logger.error("cannot write the running-repetition marker %s: %s", self.path, exc)

    def clear(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            self.logger.error("cannot remove the running-repetition marker %s: %s", self.path, exc)
