"""Write one section (``[intrinsics]``, ``[hand_eye]``) of a settings TOML file and keep everything else.

The file is edited as text, so its comments and layout survive: the
section's header and its key lines are replaced (the comments and blank lines
that lead into the next section stay with it), or the section is appended
when the file has none. The result is parsed again before it replaces the
file: the section must read back as written and every other setting must be
unchanged, else nothing is written. The file is replaced atomically (a
temporary file in the same folder, renamed over it).
"""

from __future__ import annotations

import os
import re
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w

from laif.calibration.errors import CalibrationError
from laif.common.errors import SettingsError
from laif.common.settings_loading import read_settings_file

_ANY_HEADER = re.compile(r"^[ \t]*\[\[?[ \t]*[A-Za-z0-9_.\"' -]+[ \t]*\]\]?[ \t]*(#.*)?$", re.MULTILINE)


def _header(section: str) -> re.Pattern[str]:
    return re.compile(rf"^[ \t]*\[[ \t]*{re.escape(section)}[ \t]*\][ \t]*(#.*)?$", re.MULTILINE)


def _value(value: Any) -> str:
    """A TOML value on one line (arrays inline, as the repository's settings files write them)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_value(item) for item in value) + "]"
    return tomli_w.dumps({"v": value}).strip()[len("v = ") :]


def render_section(section: str, values: Mapping[str, Any], comments: list[str] | tuple[str, ...] = ()) -> str:
    lines = [
        f"[{section}]",
        *(f"# {line}" for line in comments),
        *(f"{key} = {_value(value)}" for key, value in values.items()),
    ]
    return "\n".join(lines) + "\n"


def replace_section(
    text: str, section: str, values: Mapping[str, Any], comments: list[str] | tuple[str, ...] = ()
) -> str:
    """``text`` with ``[section]`` replaced by (or appended as) ``values``; raises ValueError if it cannot."""
    rendered = render_section(section, values, comments)
    match = _header(section).search(text)
    if match is None:
        if section in tomllib.loads(text):
            raise ValueError(
                f"[{section}] is written as dotted keys or an inline table; "
                f"write it as a [{section}] table to let the tool update it"
            )
        return (text.rstrip("\n") + "\n\n" if text.strip() else "") + rendered
    following = _ANY_HEADER.search(text, match.end())
    end = len(text) if following is None else following.start()
    body = text[match.end() : end].split("\n")
    # Keep the comments and blank lines that lead into the next section: they belong to it.
    keep = len(body)
    while keep > 0 and (not body[keep - 1].strip() or body[keep - 1].lstrip().startswith("#")):
        keep -= 1
    tail = "\n".join(body[keep:])
    return text[: match.start()] + rendered.rstrip("\n") + ("\n" + tail if tail else "\n") + text[end:]


def _without(data: dict[str, Any], section: str) -> dict[str, Any]:
    return {key: value for key, value in data.items() if key != section}


def write_section(
    path: Path, section: str, values: Mapping[str, Any], comments: list[str] | tuple[str, ...] = ()
) -> bool:
    """Write ``[section]`` into the settings file ``path`` (created if missing); True if the file was new.

    A :class:`CalibrationError` names the file when it cannot be read as
    TOML or cannot be updated without changing another setting.
    """
    created = not path.exists()
    if created:
        text = ""
        before: dict[str, Any] = {}
    else:
        try:
            before = read_settings_file(path)
        except SettingsError as exc:
            raise CalibrationError(str(exc)) from None
        text = path.read_text(encoding="utf-8")
    try:
        new_text = replace_section(text, section, values, comments)
        after = tomllib.loads(new_text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"settings file {path}: cannot update [{section}]: {exc}") from None
    expected = tomllib.loads(render_section(section, values))[section]
    if after.get(section) != expected or _without(after, section) != _without(before, section):
        raise CalibrationError(
            f"settings file {path}: cannot update [{section}] without changing other settings "
            "(is the section's layout unusual?); edit it by hand"
        )
    folder = path.resolve().parent
    if not folder.is_dir():
        raise CalibrationError(f"settings file {path}: folder {folder} does not exist")
    mode = 0o644 if created else path.stat().st_mode & 0o777
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(new_text)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except OSError as exc:
        Path(temporary).unlink(missing_ok=True)
        raise CalibrationError(f"settings file {path} cannot be written: {exc.strerror or exc}") from None
    return created


def check_writable(path: Path | None) -> None:
    """Refuse a ``--write`` file that is there but not TOML before any work (a live run moves the robot)."""
    if path is not None and path.exists():
        try:
            read_settings_file(path)
        except SettingsError as exc:
            raise CalibrationError(str(exc)) from None
