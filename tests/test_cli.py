"""The ``laif`` command line: every subcommand is listed and answers --help; benches print JSON."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from laif.cli import COMMANDS


def laif(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "laif", *args], capture_output=True, text=True, check=check,
                          timeout=120)


def test_help_lists_every_command() -> None:
    out = laif("--help").stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_its_own_help(name: str) -> None:
    assert f"laif {name}" in laif(name, "--help").stdout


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
