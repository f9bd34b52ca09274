"""Robot bridge settings: TOML sections, environment overrides, the backend chosen by ``type``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from laif.common.errors import SettingsError
from laif.common.service import load_settings
from laif.services.robot_bridge.config import SERVICE_NAME, RobotBridgeSettings, make_backend
from laif.services.robot_bridge.sim.backend import SimBackend
from laif.services.robot_bridge.ur_rtde.backend import URRTDEBackend

REPO = Path(__file__).resolve().parents[4]


def load(tmp_path: Path, text: str) -> RobotBridgeSettings:
    path = tmp_path / "robot_bridge.toml"
    path.write_text(text)
    return load_settings(RobotBridgeSettings, SERVICE_NAME, path)


def test_defaults_are_the_issue_s_numbers() -> None:
    settings = RobotBridgeSettings()
    assert settings.backend.type == "sim"
    assert (settings.loop.period_s, settings.loop.state_rate_hz, settings.loop.command_timeout_s) == (0.002, 500.0, 0.1)
    assert settings.loop.state_decimation == 1
    assert settings.limits.command_timeout_s == settings.loop.command_timeout_s
    assert isinstance(make_backend(settings), SimBackend)


def test_sections_from_toml_and_overrides_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LAIF_ROBOT_BRIDGE__BACKEND__HOST", "10.0.0.7")
    monkeypatch.setenv("LAIF_ROBOT_BRIDGE__LIMITS__JOINT_SPEED_RAD_S", "0.5")
    monkeypatch.setenv("LAIF_ROBOT_BRIDGE__LOOP__COMMAND_TIMEOUT_S", "0.2")
    settings = load(
        tmp_path,
        '[backend]\ntype = "ur_rtde"\nhost = "192.168.1.10"\n'
        "[loop]\nstate_rate_hz = 100.0\n[limits]\nmin_camera_height_m = 0.25\n"
        "[hand_eye]\ntranslation_m = [0.0, 0.0, 0.12]\n",
    )
    assert settings.backend.type == "ur_rtde" and settings.backend.host == "10.0.0.7"
    assert settings.limits.joint_speed_rad_s == 0.5 and settings.limits.min_camera_height_m == 0.25
    assert settings.loop.state_decimation == 5
    assert settings.loop.command_timeout_s == 0.2 == settings.limits.command_timeout_s
    assert settings.hand_eye.translation_m == (0.0, 0.0, 0.12)
    # Choosing ur_rtde does not import ur-rtde; connecting would.
    assert isinstance(make_backend(settings), URRTDEBackend)
    assert "rtde_control" not in sys.modules


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ('[backend]\ntype = "ur3"\n', "backend"),
        ('[backend]\ntype = "ur_rtde"\n', "backend.ur_rtde.host"),
        ('[backend]\ntype = "sim"\nlatency = 3\n', "backend.sim.latency"),
        ("[limits]\ncommand_timeout_s = 0.5\n", "loop.command_timeout_s"),
        ("[limits]\njoint_sped = 0.5\n", "limits.joint_sped"),
        ("[limits]\nmin_camera_height = 0.25\n", "limits.min_camera_height"),  # the name before the unit suffix
        ("[limits]\njoint_speed_rad_s = 4.0\n", "joint_speed_rad_s"),
        ("[loop]\nstate_rate_hz = 1000.0\n", "state_rate_hz"),
        ("[loop]\nspeedj_acceleration_rad_s2 = 1.0\n", "speedj_acceleration_rad_s2"),
        ("[hand_eye]\nquat_wxyz = [1.0, 1.0, 0.0, 0.0]\n", "hand_eye.quat_wxyz"),
        ("start_joint_positions_rad = [0.0, 0.0, 0.0, 0.0, 0.0, 6.27]\n", "start_joint_positions_rad"),
    ],
)
def test_bad_settings_are_refused_naming_the_setting(tmp_path: Path, text: str, names: str) -> None:
    with pytest.raises(SettingsError, match=names.replace(".", r"\.")):
        load(tmp_path, text)


def test_the_example_deploy_file_loads() -> None:
    settings = load_settings(RobotBridgeSettings, SERVICE_NAME, REPO / "deploy" / "robot_bridge.toml")
    assert settings.backend.type == "ur_rtde"
    assert settings.loop.period_s == 0.002
