"""``laif launch``'s host maps: validation, the entry a bad map names, the hosts selected."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from laif.common.errors import SettingsError
from laif.deployment.hostmap import load_host_map
from laif.deployment.supervisor import Launcher
from support.launch import REPO, write_map

# -- the map ----------------------------------------------------------------------------------------


def test_the_sim_map_validates_and_runs_every_service_through_this_python() -> None:
    launcher = Launcher(REPO / "deploy" / "sim.toml")
    assert launcher.runs_router and launcher.map.router is not None
    assert launcher.map.router.listen == ["tcp/127.0.0.1:7447"]
    statuses = launcher.processes
    assert sorted(statuses) == ["fusion", "perception", "robot_bridge", "viewpoint"]
    for name, status in statuses.items():
        assert status.state == "pending"
        assert status.command[:3] == [sys.executable, "-m", "laif"]
        assert status.command[-2] == "--config"
        config = Path(status.command[-1])
        assert config == REPO / "deploy" / "sim" / f"{name}.toml" and 'cell = "sim"' in config.read_text()


BAD_MAPS = {
    "unknown policy": (
        '[[service]]\nname = "x"\ncommand = ["true"]\nrestart = "sometimes"\n',
        "service[0] ('x').restart = 'sometimes'",
    ),
    "no command": ('[[service]]\nname = "x"\n', "service[0] ('x'): Value error, give exactly one of command"),
    "both command and module": ('[[service]]\nname = "x"\ncommand = ["a"]\nmodule = "m"\n', "exactly one of"),
    "typo": ('[[service]]\nname = "x"\ncomand = ["a"]\n', "service[0] ('x').comand"),
    "bad name": ('[[service]]\nname = "a/b"\ncommand = ["a"]\n', "service[0] ('a/b').name = 'a/b'"),
    "duplicate": (
        '[[service]]\nname = "x"\ncommand = ["a"]\n[[service]]\nname = "x"\ncommand = ["b"]\n',
        "'x' appears more than once",
    ),
    "negative cap": (
        '[defaults]\nmax_restarts = -1\n[[service]]\nname = "x"\ncommand = ["a"]\n',
        "defaults.max_restarts = -1",
    ),
    "router without listen": ('[router]\nhost = "pc"\n', "router.listen: Field required"),
    "not TOML": ("[[service]\n", "is not valid TOML"),
    "missing config": (
        '[[service]]\nname = "x"\ncommand = ["a"]\nconfig = "nowhere.toml"\n',
        "service 'x': config file",
    ),
    "nothing to run": ("", "nothing to run"),
}


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_a_bad_map_is_a_settings_error_naming_the_entry(tmp_path: Path, case: str) -> None:
    text, expected = BAD_MAPS[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SettingsError) as info:
        Launcher(path)
    assert expected in str(info.value) and str(path) in str(info.value)


def test_host_selection(tmp_path: Path) -> None:
    path = write_map(tmp_path, "tcp/127.0.0.1:9")
    assert load_host_map(path).hosts() == ["gpu-box", "robot-pc"]
    robot = Launcher(path, host="robot-pc")
    assert robot.runs_router and list(robot.processes) == ["echo_a"]
    gpu = Launcher(path, host="gpu-box")
    assert not gpu.runs_router and list(gpu.processes) == ["echo_b"]
    assert list(Launcher(path, services=["echo_b"]).processes) == ["echo_b"]
    with pytest.raises(SettingsError, match="no service or router for host 'laptop'.*gpu-box, robot-pc"):
        Launcher(path, host="laptop")
    with pytest.raises(SettingsError, match="no service 'echo_b' on host 'robot-pc'"):
        Launcher(path, host="robot-pc", services=["echo_b"])
