"""The service skeleton's settings: TOML with environment overrides, and every bad setting refused naming it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import tomli_w

from laif.common.errors import SettingsError
from laif.common.service import load_settings
from support.echo_service import EchoSettings


def write_settings(tmp_path: Path, endpoint: str, cell: str = "proc") -> Path:
    path = tmp_path / "echo.toml"
    path.write_text(tomli_w.dumps({"cell": cell, "zenoh": {"mode": "client", "connect": [endpoint]}}))
    return path


def test_settings_from_toml_with_environment_override(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_settings(tmp_path, "tcp/127.0.0.1:9")
    monkeypatch.setenv("LAIF_ECHO__SUFFIX", "elsewhere")
    monkeypatch.setenv("LAIF_ECHO__ZENOH__MODE", "peer")
    settings = load_settings(EchoSettings, "echo", path)
    assert settings.cell == "proc"
    assert settings.suffix == "elsewhere"
    assert settings.zenoh.mode == "peer"
    assert settings.zenoh.connect == ["tcp/127.0.0.1:9"]


def test_bad_setting_names_the_setting_value_and_source(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[zenoh]\nmode = "satellite"\n')
    with pytest.raises(SettingsError) as info:
        load_settings(EchoSettings, "echo", path)
    text = str(info.value)
    assert "echo.zenoh.mode" in text and "'satellite'" in text and "LAIF_ECHO__ZENOH__MODE" in text
    path.write_text('colour = "blue"\n')
    with pytest.raises(SettingsError, match="echo.colour"):
        load_settings(EchoSettings, "echo", path)
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(EchoSettings, "echo", tmp_path / "missing.toml")
    path.write_text("cell = \n")
    with pytest.raises(SettingsError, match="not valid TOML"):
        load_settings(EchoSettings, "echo", path)


def test_a_settings_file_that_is_a_folder_unreadable_or_not_utf8_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(SettingsError, match=f"settings file {tmp_path} is a folder, not a TOML file"):
        load_settings(EchoSettings, "echo", tmp_path)
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes('suffix = "d\u00e9j\u00e0"\n'.encode("latin-1"))
    with pytest.raises(SettingsError, match=r"latin1.toml is not UTF-8 text \(byte 11"):
        load_settings(EchoSettings, "echo", latin1)
    if os.geteuid() != 0:  # root reads any file
        locked = tmp_path / "locked.toml"
        locked.write_text('suffix = "x"\n')
        locked.chmod(0)
        with pytest.raises(SettingsError, match="locked.toml cannot be read: permission denied"):
            load_settings(EchoSettings, "echo", locked)


def test_an_environment_variable_naming_no_setting_is_refused_with_the_closest(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_ECHO__SUFIX", "x")
    with pytest.raises(
        SettingsError,
        match="environment variable LAIF_ECHO__SUFIX names no setting of echo; did you mean LAIF_ECHO__SUFFIX[?]",
    ):
        load_settings(EchoSettings, "echo")
    monkeypatch.delenv("LAIF_ECHO__SUFIX")
    monkeypatch.setenv("LAIF_ECHO__ZENOH__CONECT", '["tcp/127.0.0.1:9"]')
    with pytest.raises(
        SettingsError,
        match="LAIF_ECHO__ZENOH__CONECT names no setting of echo.zenoh; did you mean LAIF_ECHO__ZENOH__CONNECT[?]",
    ):
        load_settings(EchoSettings, "echo")
    monkeypatch.delenv("LAIF_ECHO__ZENOH__CONECT")
    monkeypatch.setenv("LAIF_ECHO__XYZZY", "1")
    with pytest.raises(SettingsError, match="LAIF_ECHO__XYZZY names no setting of echo; its settings: cell, log_level"):
        load_settings(EchoSettings, "echo")
    monkeypatch.delenv("LAIF_ECHO__XYZZY")
    monkeypatch.setenv("LAIF_ECHO__SUFFIX__PART", "x")
    with pytest.raises(SettingsError, match="the setting echo.suffix has no sub-settings"):
        load_settings(EchoSettings, "echo")
    monkeypatch.delenv("LAIF_ECHO__SUFFIX__PART")
    monkeypatch.setenv("laif_echo__suffix", "lower-case names work as in pydantic-settings")
    assert load_settings(EchoSettings, "echo").suffix == "lower-case names work as in pydantic-settings"


def test_invalid_json_in_an_environment_variable_names_the_variable_and_its_value(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("LAIF_ECHO__ZENOH", "{mode: peer}")
    with pytest.raises(SettingsError) as info:
        load_settings(EchoSettings, "echo")
    assert str(info.value).startswith(
        "environment variable LAIF_ECHO__ZENOH = '{mode: peer}' is not valid JSON, "
        "which the setting echo.zenoh needs: Expecting property name"
    )
    monkeypatch.delenv("LAIF_ECHO__ZENOH")
    monkeypatch.setenv("LAIF_ECHO__ZENOH__MODE", "peer")  # a plain string: not JSON, and need not be
    monkeypatch.setenv("LAIF_ECHO__ZENOH__CONNECT", "tcp/127.0.0.1:9")
    with pytest.raises(
        SettingsError,
        match="LAIF_ECHO__ZENOH__CONNECT = 'tcp/127.0.0.1:9' is not valid JSON, "
        "which the setting echo.zenoh.connect needs",
    ):
        load_settings(EchoSettings, "echo")


def test_the_environment_variable_of_a_tagged_union_setting_has_no_tag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typing import Annotated, Literal

    from pydantic import BaseModel, ConfigDict, Field

    from laif.common.service import ServiceSettings

    class Sim(BaseModel):
        model_config = ConfigDict(extra="forbid")
        type: Literal["sim"] = "sim"

    class Real(BaseModel):
        model_config = ConfigDict(extra="forbid")
        type: Literal["real"] = "real"
        host: str

    class Tagged(ServiceSettings):
        backend: Annotated[Sim | Real, Field(discriminator="type")] = Field(default_factory=Sim)

    path = tmp_path / "tagged.toml"
    path.write_text('[backend]\ntype = "real"\n')
    with pytest.raises(SettingsError) as info:
        load_settings(Tagged, "tagged", path)
    text = str(info.value)
    assert "tagged.backend.real.host" in text and f"({path} or $LAIF_TAGGED__BACKEND__HOST)" in text
    monkeypatch.setenv("LAIF_TAGGED__BACKEND__HOST", "10.0.0.7")
    assert load_settings(Tagged, "tagged", path).backend == Real(host="10.0.0.7")
    monkeypatch.delenv("LAIF_TAGGED__BACKEND__HOST")
    monkeypatch.setenv("LAIF_TAGGED__BACKEND__REAL__HOST", "10.0.0.7")
    with pytest.raises(
        SettingsError,
        match="LAIF_TAGGED__BACKEND__REAL__HOST names no setting of tagged.backend; "
        "'real' is a tagged.backend type, not a setting: "
        "did you mean LAIF_TAGGED__BACKEND__HOST[?]",
    ):
        load_settings(Tagged, "tagged", path)
