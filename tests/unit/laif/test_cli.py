"""The ``laif`` command line run in-process: usage and runtime failures named, ``simulate``'s repetitions,
``refuse --check``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from support.robot import circling_state

# -- input checks and exit statuses: 0 success, 1 runtime failure, 2 usage error, 141 closed stdout -----------


def run_main(argv: list[str]) -> int:
    """``laif.cli.main`` in this process; argparse's usage errors exit: their status is returned."""
    from laif.cli import main

    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize("command", ["simulate", "demo"])
@pytest.mark.parametrize(
    ("reps", "message"),
    [("0", "must be at least 1, not 0"), ("-1", "must be at least 1, not -1"), ("two", "'two' is not a whole number")],
)
def test_reps_must_be_a_positive_number_a_usage_error(
    command: str, reps: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_main([command, "--reps", reps]) == 2
    err = capsys.readouterr().err
    assert f"laif {command}: error: argument --reps: {message}" in err and "usage:" in err


def test_simulate_runs_exactly_the_repetitions_asked_for(capsys: pytest.CaptureFixture[str]) -> None:
    assert run_main(["simulate", "paper2d", "--reps", "1", "--json"]) == 0
    assert [row["rep"] for row in json.loads(capsys.readouterr().out)] == [1]


def test_a_settings_file_that_is_a_folder_or_not_utf8_is_a_runtime_failure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run_main(["fusion", "--config", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert f"laif fusion: error: settings file {tmp_path} is a folder" in err and "Traceback" not in err
    latin1 = tmp_path / "fusion.toml"
    latin1.write_bytes('skill = "caf\u00e9"\n'.encode("latin-1"))
    assert run_main(["fusion", "--config", str(latin1)]) == 1
    assert f"laif fusion: error: settings file {latin1} is not UTF-8 text" in capsys.readouterr().err


def test_a_misspelt_environment_variable_is_refused_naming_the_closest_setting(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Were the misspelt name not checked, the bad log level would be the error (and no service starts either way).
    monkeypatch.setenv("LAIF_FUSION__LOG_LEVEL", "LOUD")
    monkeypatch.setenv("LAIF_FUSION__LAG_SECS", "0.1")
    assert run_main(["fusion"]) == 1
    assert (
        "laif fusion: error: environment variable LAIF_FUSION__LAG_SECS names no setting of fusion; "
        "did you mean LAIF_FUSION__LAG_S?"
    ) in capsys.readouterr().err
    monkeypatch.delenv("LAIF_FUSION__LAG_SECS")
    monkeypatch.setenv("LAIF_FUSION__ZENOH__MODEE", "peer")
    assert run_main(["fusion"]) == 1
    assert (
        "environment variable LAIF_FUSION__ZENOH__MODEE names no setting of fusion.zenoh; "
        "did you mean LAIF_FUSION__ZENOH__MODE?"
    ) in capsys.readouterr().err


def test_invalid_json_in_an_environment_variable_is_refused_naming_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LAIF_FUSION__ZENOH__CONNECT", "[tcp/127.0.0.1:7447")
    assert run_main(["fusion"]) == 1
    err = capsys.readouterr().err
    assert (
        "laif fusion: error: environment variable LAIF_FUSION__ZENOH__CONNECT = '[tcp/127.0.0.1:7447' "
        "is not valid JSON, which the setting fusion.zenoh.connect needs"
    ) in err
    assert "Traceback" not in err and "pydantic" not in err


def test_a_bad_setting_value_is_a_runtime_failure_naming_the_setting(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("LAIF_FUSION__LAG_S", "-1")
    assert run_main(["fusion"]) == 1
    assert "laif fusion: error: setting fusion.lag_s = '-1' ($LAIF_FUSION__LAG_S)" in capsys.readouterr().err


def write_recording_without_repetitions(path: Path) -> None:
    from laif.common import keys
    from laif.common.recording import RecordingWriter
    from laif.services.fusion.settings import FusionSettings

    with RecordingWriter(path) as writer:
        writer.add_metadata("laif.recording", {"software": "laif", "cell": "rec", "keys": ["laif/rec/**"]})
        writer.add_metadata("laif.service.fusion", {"settings": FusionSettings().model_dump(mode="json")})
        for k in range(3):
            state = circling_state(1_700_000_000_000_000_000 + k * 2_000_000, k * 0.002)
            writer.write_message(keys.ROBOT_STATE.key("rec"), state, state.stamp_ns + 500_000)


def test_fuse_check_fails_when_nothing_was_fused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "idle.mcap"
    write_recording_without_repetitions(path)
    assert run_main(["fuse", str(path), "-o", str(tmp_path / "plain")]) == 0  # without --check: a warning
    assert "nothing to re-fuse" in capsys.readouterr().out
    assert run_main(["fuse", str(path), "-o", str(tmp_path / "checked"), "--check"]) == 1
    assert (
        "laif fuse: check failed: nothing was re-fused: no repetition of skill 'default' started in the recording"
    ) in capsys.readouterr().err


def test_laif_refuse_still_runs_laif_fuse_and_says_once_that_it_is_renamed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "idle.mcap"
    write_recording_without_repetitions(path)
    assert run_main(["fuse", str(path), "-o", str(tmp_path / "new"), "--check"]) == 1
    new = capsys.readouterr()
    assert run_main(["refuse", str(path), "-o", str(tmp_path / "old"), "--check"]) == 1
    old = capsys.readouterr()
    assert old.out.replace("old", "new") == new.out  # the same command, the same result
    notice = "laif refuse: deprecated: the command is renamed to laif fuse (the old name goes in the next release)"
    assert old.err.splitlines() == [notice, *new.err.splitlines()]
    assert "deprecated" not in new.err
    from laif.cli import build_parser

    assert "renamed to `laif fuse`" in build_parser().format_help()
