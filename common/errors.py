"""The project's exception hierarchy: every error LAIF raises on purpose is a :class:`LaifError`."""

from __future__ import annotations


class LaifError(Exception):
    """Base class of every error raised deliberately by LAIF."""


class InvalidMessage(LaifError):
    """A payload that does not decode into a valid message.

    ``field`` names the offending field (dotted path, empty for the whole
    payload) and ``value`` holds a short representation of what was received.
    """

    def __init__(self, model: str, field: str, value: object, reason: str) -> None:
        self.model = model
        self.field = field
        self.value = value
        self.reason = reason
        where = f"field '{field}'" if field else "payload"
        super().__init__(f"invalid {model}: {where} = {_short(value)}: {reason}")


class SettingsError(LaifError):
    """A setting (TOML file or environment override) with a bad value, naming the setting."""


class ModelFileError(SettingsError):
    """A configured model file (weights) that is missing or unreadable."""


def _short(value: object, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class OversizedPayload(InvalidMessage):
    """A payload larger than its message type allows, refused before it was decoded."""
