"""The ``laif`` command line: every subcommand is listed and answers --help; benches print JSON."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from laif.cli import COMMANDS
from support.robot import circling_state


def laif(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "laif", *args], capture_output=True, text=True, check=check, timeout=120
    )


def test_help_lists_every_command() -> None:
    out = laif("--help").stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_its_own_help(name: str) -> None:
    assert f"laif {name}" in laif(name, "--help").stdout


def test_version_is_the_installed_package_version() -> None:
    from importlib.metadata import version

    result = laif("--version")
    assert result.stdout.strip() == f"laif {version('laif')}"


def test_unknown_command_is_a_usage_error() -> None:
    result = laif("teleport", check=False)
    assert result.returncode == 2 and "invalid choice" in result.stderr


def test_schemas_json_lists_every_topic_with_its_schema() -> None:
    from laif.common.keys import TOPICS

    schemas = json.loads(laif("schemas", "--json").stdout)
    assert set(schemas) == {t.name for t in TOPICS}
    assert schemas["robot_state"]["schema"]["title"] == "RobotState"


def test_bench_messages_prints_one_json_object_of_numbers() -> None:
    result = json.loads(laif("bench", "messages", "--quick", "--json").stdout)
    assert set(result["encode_decode_us"]) >= {"RobotState", "FingertipObservation", "CameraTwistCommand"}
    assert all(value > 0 for value in result["encode_decode_us"].values())
    assert result["zenoh_latency_us"]["received"] == result["zenoh_latency_us"]["sent"]
    assert result["zenoh_latency_us"]["p99"] >= result["zenoh_latency_us"]["p50"] > 0


def test_a_runtime_failure_exits_with_1_in_a_subprocess_too(tmp_path: Path) -> None:
    result = laif("record", "info", str(tmp_path / "missing.mcap"), check=False)
    assert result.returncode == 1
    assert "laif record: error:" in result.stderr and "Traceback" not in result.stderr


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


@pytest.mark.parametrize("command", ["schemas", "record-info"])
def test_a_closed_stdout_ends_quietly_without_a_traceback(command: str, tmp_path: Path) -> None:
    if command == "schemas":
        args = ["schemas", "--json"]
    else:
        write_recording_without_repetitions(tmp_path / "idle.mcap")
        args = ["record", "info", "--json", str(tmp_path / "idle.mcap")]
    # `laif ... | head -c 0`: the reading end of the pipe is closed before anything is written.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        result = subprocess.run(
            [sys.executable, "-m", "laif", *args],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write_end)
    assert result.returncode == 141
    assert result.stderr == ""


def test_a_pipe_closed_after_the_first_bytes_ends_quietly_too() -> None:
    result = subprocess.run(
        f"{shlex.quote(sys.executable)} -m laif schemas --json | head -c 10",
        shell=True,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0 and len(result.stdout) == 10
    assert "Traceback" not in result.stderr and "BrokenPipeError" not in result.stderr
