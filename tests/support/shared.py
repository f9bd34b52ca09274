"""The models and media the perception tests need, from ../shared or where the environment says (.ci/run)."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def shared_path(env: str, default: str) -> Path:
    """A folder of ../shared found through the environment variable ``env``, else ``../shared/<default>``."""
    return Path(os.environ.get(env, str(REPO.parent / "shared" / default)))
