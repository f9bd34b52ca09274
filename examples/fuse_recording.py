"""Re-fuse a recorded session (``laif record``) offline into a model store, and say whether each repetition's
model is the one the live service trained, bit for bit.

    python examples/fuse_recording.py SESSION.mcap STORE_DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

from laif.recording.fuse import fuse


def main(recording: Path, store: Path) -> None:
    result = fuse(recording, store)
    for rep in result.repetitions:
        same = {
            True: "the live model, bit for bit",
            False: "differs from the live model",
            None: "(live model not recorded)",
        }[rep.identical_to_live]
        print(f"repetition {rep.repetition}: {rep.outcome}, {rep.ticks} ticks, {rep.observations} observations: {same}")
    for warning in result.warnings:
        print(f"warning: {warning}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
