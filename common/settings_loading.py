"""The checks behind :func:`laif.common.service.load_settings`: the settings file, the environment overrides.

Every problem is a :class:`~laif.common.errors.SettingsError` that names the
file or the environment variable, so a service refuses to start with one
line instead of a traceback:

- a settings file that is missing, a folder, unreadable, not UTF-8 or not TOML;
- a ``LAIF_<SERVICE>__...`` variable that names no setting (a misspelt name
  would otherwise be ignored without a word), with the closest setting;
- a variable whose value is not the JSON a structured setting needs;
- the environment variable of a setting a validation error names (the tag of
  a tagged union, e.g. ``ur_rtde`` in ``backend.ur_rtde.host``, is part of
  the error's location but not of the variable: ``..._BACKEND__HOST``).
"""

from __future__ import annotations

import difflib
import json
import os
import re
import tomllib
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple, Union, get_args, get_origin

from pydantic import BaseModel

from laif.common.errors import SettingsError

NESTED = "__"


def read_settings_file(path: Path | str) -> dict[str, Any]:
    """The values of a TOML settings file, or a :class:`SettingsError` naming the file and what is wrong."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SettingsError(f"settings file {path} does not exist") from None
    except IsADirectoryError:
        raise SettingsError(f"settings file {path} is a folder, not a TOML file") from None
    except PermissionError:
        raise SettingsError(f"settings file {path} cannot be read: permission denied") from None
    except OSError as exc:
        raise SettingsError(f"settings file {path} cannot be read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SettingsError(
            f"settings file {path} is not UTF-8 text (byte {exc.start}: "
            f"{data[exc.start : exc.start + 1]!r}); TOML files are UTF-8"
        ) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"settings file {path} is not valid TOML: {exc}") from None


# -- the model's structure -------------------------------------------------------------------------
# A "section" is a pydantic model whose fields nest in environment names
# (e.g. LAIF_ROBOT_BRIDGE__LIMITS__JOINT_SPEED_RAD_S).


class _Field(NamedTuple):
    name: str
    annotation: Any
    discriminator: Any


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _section_fields(section: type[BaseModel]) -> list[tuple[list[str], _Field]]:
    """The fields of a section, each with the names (field name, aliases) an environment variable may use."""
    return [
        (
            [name, *(a for a in (info.alias, info.validation_alias) if isinstance(a, str))],
            _Field(name, info.annotation, info.discriminator),
        )
        for name, info in section.model_fields.items()
    ]


def _members(annotation: Any) -> tuple[list[type], bool]:
    """The sections a field's type holds (several for a union), and whether it takes any sub-key (dict, Any)."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _members(get_args(annotation)[0])
    if annotation is Any:
        return [], True
    if _is_section(annotation):
        return [annotation], False
    if origin in (Union, types.UnionType):
        models: list[type] = []
        open_ = False
        for arg in get_args(annotation):
            sub, sub_open = _members(arg)
            models += [m for m in sub if m not in models]
            open_ = open_ or sub_open
        return models, open_
    if annotation is dict or origin is dict or (isinstance(origin, type) and issubclass(origin, Mapping)):
        return [], True
    return [], False


def _structured(annotation: Any) -> bool:
    """Whether the environment source reads this type as JSON (models, lists, tuples, sets, dicts)."""
    models, open_ = _members(annotation)
    if models or open_:
        return True
    origin = get_origin(annotation)
    if origin is Annotated:
        return _structured(get_args(annotation)[0])
    if origin in (Union, types.UnionType):
        return any(_structured(arg) for arg in get_args(annotation))
    return (
        annotation in (list, tuple, set, frozenset)
        or origin in (list, tuple, set, frozenset)
        or (isinstance(origin, type) and issubclass(origin, Sequence) and origin not in (str, bytes))
    )


def _fields(models: list[type]) -> dict[str, tuple[str, _Field]]:
    """Lower-case names (and aliases) of the fields of the sections ``models`` -> (field name, field)."""
    fields: dict[str, tuple[str, _Field]] = {}
    for model in models:
        for names, field in _section_fields(model):
            for key in names:
                if key:
                    fields.setdefault(key.lower(), (field.name, field))
    return fields


def _tags(models: list[type], discriminator: Any) -> dict[str, type]:
    """Labels a validation error may put after a union field: tag values and class names -> the member."""
    labels: dict[str, type] = {}
    for model in models:
        field = _fields([model]).get(discriminator.lower()) if isinstance(discriminator, str) else None
        if field is not None and get_origin(field[1].annotation) is Literal:
            for value in get_args(field[1].annotation):
                labels.setdefault(str(value), model)
    for model in models:
        labels.setdefault(model.__name__, model)
    return labels


def _takes_unknown(models: list[type]) -> bool:
    """Whether a section keeps unknown keys (``extra = "allow"``): any name below it is a setting."""
    for model in models:
        config = getattr(model, "model_config", None) or getattr(model, "__pydantic_config__", None) or {}
        if config.get("extra") == "allow":
            return True
    return False


# -- environment variables -------------------------------------------------------------------------


def _own_variables(prefix: str, environ: Mapping[str, str]) -> list[tuple[str, str]]:
    """The environment variables with the service's prefix (matched like pydantic-settings: any case)."""
    return sorted((name, value) for name, value in environ.items() if name.lower().startswith(prefix.lower()))


def check_environment(
    model: type[BaseModel], service_name: str, prefix: str, environ: Mapping[str, str] | None = None
) -> None:
    """Refuse a ``<prefix>...`` variable that names no setting of ``model``, naming the closest one."""
    environ = os.environ if environ is None else environ
    for name, _value in _own_variables(prefix, environ):
        chunks = name[len(prefix) :].split(NESTED)
        models: list[type] = [model]
        labels: dict[str, type] = {}
        path: list[str] = []
        for index, chunk in enumerate(chunks):
            if _takes_unknown(models):
                break
            where = ".".join([service_name, *path])
            fields = _fields(models)
            if chunk.lower() not in fields:
                close = difflib.get_close_matches(chunk.lower(), list(fields), n=1, cutoff=0.6)
                tag = next((label for label in labels if label.lower() == chunk.lower()), None)
                if tag is not None and index + 1 < len(chunks):
                    # The tag of a tagged union (``type = "ur_rtde"``) is a value, not a level of the name.
                    suggested = prefix + NESTED.join([*path, *chunks[index + 1 :]]).upper()
                    hint = f"{tag!r} is a {where} type, not a setting: did you mean {suggested}?"
                elif close:
                    suggested = prefix + NESTED.join([*path, fields[close[0]][0], *chunks[index + 1 :]]).upper()
                    hint = f"did you mean {suggested}?"
                else:
                    hint = "its settings: " + ", ".join(sorted({n for n, _f in fields.values()}))
                raise SettingsError(f"environment variable {name} names no setting of {where}; {hint}")
            field_name, field = fields[chunk.lower()]
            path.append(field_name)
            models, open_ = _members(field.annotation)
            labels = _tags(models, field.discriminator) if len(models) > 1 else {}
            if open_:
                break
            if not models and index + 1 < len(chunks):
                raise SettingsError(
                    f"environment variable {name}: the setting {where}.{field_name} has no sub-settings "
                    f"(set {prefix}{NESTED.join(path).upper()} itself)"
                )


def _target(model: type[BaseModel], chunks: list[str]) -> tuple[list[str], Any] | None:
    """The field path and type an environment variable's name chunks address, or None."""
    models: list[type] = [model]
    path: list[str] = []
    annotation: Any = None
    for chunk in chunks:
        fields = _fields(models)
        if chunk.lower() not in fields:
            return None
        field_name, field = fields[chunk.lower()]
        path.append(field_name)
        annotation = field.annotation
        models, open_ = _members(annotation)
        if open_:
            break
    return path, annotation


def environment_parse_error(
    exc: Exception, model: type[BaseModel], service_name: str, prefix: str, environ: Mapping[str, str] | None = None
) -> SettingsError:
    """A pydantic-settings error parsing an environment value, as a SettingsError naming the variable."""
    environ = os.environ if environ is None else environ
    cause = exc.__cause__ or exc.__context__
    reason = str(cause) if cause is not None else str(exc)
    match = re.search(r'field "([^"]+)"', str(exc))
    field = match.group(1) if match else None
    if field is None:
        return SettingsError(f"settings of {service_name}: {exc}")
    head = (prefix + field).lower()
    candidates = [
        (name, value)
        for name, value in _own_variables(prefix, environ)
        if name.lower() == head or name.lower().startswith(head + NESTED)
    ]

    def not_json(value: str) -> bool:
        try:
            json.loads(value)
        except ValueError:
            return True
        return False

    culprits = []
    for name, value in candidates:
        target = _target(model, name[len(prefix) :].split(NESTED))
        if target is not None and _structured(target[1]) and not_json(value):
            culprits.append((name, value, ".".join([service_name, *target[0]])))
    if not culprits:
        culprits = [(name, value, f"{service_name}.{field}") for name, value in candidates if not_json(value)] or [
            (name, value, f"{service_name}.{field}") for name, value in candidates
        ]
    if not culprits:
        return SettingsError(f"setting {service_name}.{field}: cannot read its environment override: {reason}")
    name, value, setting = culprits[0]
    return SettingsError(
        f"environment variable {name} = {value!r} is not valid JSON, which the setting {setting} needs: {reason}"
    )


def env_name_of(model: type[BaseModel], prefix: str, loc: Sequence[int | str]) -> str:
    """The environment variable of the setting at a validation error's ``loc``.

    The variable stops at a list or dict (its value is the JSON of the whole
    list), and skips the labels pydantic adds after a union field (the tag
    of a tagged union, or the member's class name).
    """
    parts: list[str] = []
    models: list[type] = [model]
    labels: dict[str, type] = {}
    for part in loc:
        if not isinstance(part, str):
            break
        if labels and part in labels and part.lower() not in _fields(models):
            models, labels = [labels[part]], {}
            continue
        labels = {}
        fields = _fields(models)
        parts.append(fields[part.lower()][0] if part.lower() in fields else part)
        if part.lower() not in fields:
            break
        field = fields[part.lower()][1]
        models, open_ = _members(field.annotation)
        if open_ or not models:
            break
        if len(models) > 1:
            labels = _tags(models, field.discriminator)
    return prefix + NESTED.join(parts).upper()
