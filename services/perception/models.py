"""Model files: default paths under ``$LAIF_MODELS`` and the start-up check. Nothing is ever downloaded."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from laif.common.errors import ModelFileError, SettingsError

MODELS_ENV = "LAIF_MODELS"


def default_model_path(filename: str) -> Path | None:
    """``$LAIF_MODELS/<filename>`` when ``LAIF_MODELS`` is set, else None (the setting must then be given)."""
    folder = os.environ.get(MODELS_ENV)
    return Path(folder) / filename if folder else None


def env_name(setting: str) -> str:
    """The environment override of a dotted setting, e.g. ``LAIF_PERCEPTION__HAND__MODEL_PATH``."""
    return "LAIF_" + setting.upper().replace(".", "__")


def require_perception_extra(what: str, *modules: str) -> None:
    """Raise :class:`SettingsError` naming the perception extra when one of ``modules`` does not import (an install
    without it: ``./run demo`` sets up the core, which runs the simulated camera only)."""
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise SettingsError(
                f"{what} needs {module}, which is not installed ({exc}): install the perception "
                "extra, pip install 'laif[perception]'"
            ) from None


def read_model_file(path: Path | None, setting: str, what: str) -> bytes:
    """The bytes of a configured model file, or :class:`ModelFileError` naming the setting and the path."""
    if path is None:
        raise ModelFileError(
            f"setting {setting} is not set and ${MODELS_ENV} is not set: give the path of the {what} "
            f"(TOML or ${env_name(setting)}); model files are never downloaded"
        )
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ModelFileError(
            f"setting {setting} = '{path}': no such file (the {what}); model files are never downloaded"
        ) from None
    except OSError as exc:
        raise ModelFileError(f"setting {setting} = '{path}': cannot read the {what}: {exc}") from None
    if not data:
        raise ModelFileError(f"setting {setting} = '{path}': the {what} file is empty")
    return data
