"""Every shipped settings file validates, and says why wherever it departs from a default.

The shipped files are the TOML files under ``deploy/``: a service's settings
(``<service>.toml``, e.g. ``deploy/lab/fusion.toml``, loaded as that service
loads it, :func:`~laif.common.service.load_settings`) or a host map
(``lab.toml``, ``sim.toml``, :func:`~laif.deployment.hostmap.load_host_map`).

The rule, checked on the file's text: a key whose value differs from its
field's default carries a comment, at the end of its line or on the line
just above it. A table is not compared as a whole but key by key, against the
defaults of the model it validated into (e.g. the ``ur_rtde`` backend's); a
field whose default is ``None`` (not set) or that has none (required) has no
default to differ from, and the names of things (:data:`NAMES`: the cell, a
host, a camera, a skill) are the file's to give, their defaults placeholders.
Values equal to the default need no comment. The
comment is what tells a lab why a value is not the default; the test cannot
judge its words, only that it is there.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel
from pydantic_core import PydanticUndefined, to_jsonable_python

from laif.common.service import ServiceSettings, load_settings
from laif.deployment.hostmap import load_host_map
from laif.services.fusion.settings import FusionSettings
from laif.services.perception.settings import PerceptionSettings
from laif.services.robot_bridge.config import SERVICE_NAME as ROBOT_BRIDGE
from laif.services.robot_bridge.config import RobotBridgeSettings
from laif.services.viewpoint.service import ViewpointServiceSettings
from laif.viz.service import VizSettings

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"
#: A settings file's name -> its model and the service name it is loaded under.
SERVICES: dict[str, tuple[type[ServiceSettings], str]] = {
    "robot_bridge": (RobotBridgeSettings, ROBOT_BRIDGE),
    "fusion": (FusionSettings, "fusion"),
    "viewpoint": (ViewpointServiceSettings, "viewpoint"),
    "perception": (PerceptionSettings, "perception"),
    "viz": (VizSettings, "viz"),
}
HOST_MAPS = ("lab", "sim")
#: Fields that name a thing of the deployment: every file gives its own, the default is only a placeholder.
NAMES = frozenset({"cell", "host", "camera", "skill"})
SHIPPED = sorted(DEPLOY.rglob("*.toml"))

Path_ = tuple[str | int, ...]
_TABLE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.-]+)\s*\]")
_TABLE_ARRAY = re.compile(r"^\s*\[\[\s*([A-Za-z0-9_.-]+)\s*\]\]")
_KEY = re.compile(r"^\s*([A-Za-z0-9_-]+)\s*=")
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'[^\']*\'')


def _load(path: Path, monkeypatch: pytest.MonkeyPatch) -> BaseModel:
    if path.stem in HOST_MAPS:
        return load_host_map(path)
    model, service = SERVICES[path.stem]
    for name in [name for name in os.environ if name.startswith("LAIF_")]:
        monkeypatch.delenv(name)  # the file's values, not this shell's overrides
    return load_settings(model, service, path)


def _lines(text: str) -> dict[Path_, int]:
    """The line of each key (its table's path, then the key) and of each table's header, by their path."""
    lines: dict[Path_, int] = {}
    table: Path_ = ()
    counts: dict[Path_, int] = {}
    for number, line in enumerate(text.splitlines()):
        if match := _TABLE_ARRAY.match(line):
            name = tuple(match.group(1).split("."))
            counts[name] = counts.get(name, -1) + 1
            table = (*name, counts[name])
            lines[table] = number
        elif match := _TABLE.match(line):
            table = tuple(match.group(1).split("."))
            lines[table] = number
        elif match := _KEY.match(line):
            lines[(*table, match.group(1))] = number
    return lines


def _commented(lines: list[str], number: int) -> bool:
    """Whether line ``number`` ends in a comment or the line above it is one."""
    return "#" in _STRING.sub('""', lines[number]) or (number > 0 and lines[number - 1].lstrip().startswith("#"))


def _field_name(model: type[BaseModel], key: str) -> str:
    for name, info in model.model_fields.items():
        if key in (name, info.alias, info.validation_alias):
            return name
    raise AssertionError(f"{key} is no field of {model.__name__}")


def _departures(data: dict[str, Any], loaded: BaseModel, path: Path_ = ()) -> Iterator[tuple[Path_, Any, Any]]:
    """The keys of ``data`` (the file's values, ``loaded`` their model) whose value is not their field's default:
    their path, the value and the default."""
    for key, value in data.items():
        name = _field_name(type(loaded), key)
        current = getattr(loaded, name)
        if name in NAMES:
            continue
        if isinstance(current, BaseModel):
            yield from _departures(value, current, (*path, key))
        elif isinstance(current, list) and current and all(isinstance(item, BaseModel) for item in current):
            for index, (item, model) in enumerate(zip(value, current, strict=True)):
                yield from _departures(item, model, (*path, key, index))
        else:
            info = type(loaded).model_fields[name]
            default = info.get_default(call_default_factory=True)
            if default is None or default is PydanticUndefined:
                continue
            if to_jsonable_python(current) != to_jsonable_python(default):
                yield (*path, key), value, default


def test_every_toml_file_under_deploy_is_a_settings_file_or_a_host_map() -> None:
    assert SHIPPED and all(path.stem in SERVICES or path.stem in HOST_MAPS for path in SHIPPED), SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda path: str(path.relative_to(DEPLOY)))
def test_a_shipped_file_validates_and_comments_every_value_that_is_not_the_default(
    path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    loaded = _load(path, monkeypatch)
    text = path.read_text(encoding="utf-8")
    lines = _lines(text)
    silent = [
        f"{'.'.join(map(str, where))} = {value!r} (default {default!r}), line {lines[where] + 1}"
        for where, value, default in _departures(tomllib.loads(text), loaded)
        if not _commented(text.splitlines(), lines[where])
    ]
    assert not silent, (
        f"{path.relative_to(DEPLOY)}: values other than the default without a comment saying why:\n" + "\n".join(silent)
    )
