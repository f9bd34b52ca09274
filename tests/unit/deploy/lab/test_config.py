"""The two-machine lab deployment's files: host map, settings, systemd units, and the fault benchmark's lab.

The lab's certificates are checked in ``tests/*/laif/tools/test_certs.py``, its Zenoh security on loopback in
``tests/integration/deploy/lab/test_security.py``, the multi-host behaviour (a real network boundary in Linux namespaces) in
``tests/system/deploy/lab/test_netns.py``; these checks need no privileges and run anywhere.
"""

from __future__ import annotations

import importlib
import json
import os
import shlex
import tomllib
from pathlib import Path

import pytest
import zenoh

from laif.bench.faults import namespaces, report
from laif.bench.faults.lab import service_settings
from laif.bench.faults.scenarios import DATA_BACK_TARGET_S, LIVELINESS_LOST_TARGET_S
from laif.common.bus import LEASE_MS
from laif.common.errors import SettingsError
from laif.common.service import load_settings
from laif.deployment.hostmap import load_host_map
from laif.tools.certs import IDENTITIES, ROUTER_CREDENTIALS_DIR, ROUTER_UNIT, TEMPLATES, render
from laif.tools.sysctl import LAB_LINK_SYSCTL, read_sysctl_conf, tcp_give_up_s, tcp_retries2_timeout_s

DEPLOY = Path(__file__).resolve().parents[4] / "deploy"


@pytest.mark.parametrize(
    "name, model_path, service",
    [
        ("robot_bridge", "laif.services.robot_bridge.config:RobotBridgeSettings", "robot-bridge"),
        ("fusion", "laif.services.fusion.settings:FusionSettings", "fusion"),
        ("viewpoint", "laif.services.viewpoint.service:ViewpointServiceSettings", "viewpoint"),
        ("perception", "laif.services.perception.settings:PerceptionSettings", "perception"),
    ],
)
def test_every_lab_settings_file_loads_and_uses_its_own_identity(name: str, model_path: str, service: str) -> None:
    module, cls = model_path.split(":")
    settings = load_settings(getattr(importlib.import_module(module), cls), service, DEPLOY / "lab" / f"{name}.toml")
    assert settings.cell == "lab1"
    # Its own unit's credential (LoadCredential=zenoh.json5:...), readable by that unit's user only.
    assert settings.zenoh.config_file == Path(f"/run/credentials/laif-{service}.service/zenoh.json5")
    endpoint = settings.zenoh.connect[0]
    # The robot PC's services use the loopback router; only the GPU box crosses the network, over TLS.
    assert endpoint == ("tls/robot-pc:7448" if name == "perception" else "tcp/127.0.0.1:7447")


def test_the_stop_budget_of_a_lost_link_fits_the_watchdog_timeout() -> None:
    """max_observation_gap_s + deceleration from the speeds the camera limits allow <= watchdog + 0.1 s."""
    robot = tomllib.loads((DEPLOY / "lab" / "robot_bridge.toml").read_text())
    viewpoint = tomllib.loads((DEPLOY / "lab" / "viewpoint.toml").read_text())
    watchdog = robot["loop"]["command_timeout_s"]
    assert viewpoint["max_observation_gap_s"] == watchdog
    assert viewpoint["max_observation_gap_s"] > 1 / 14 + 0.02  # above the detector's period plus jitter
    # Joint speeds of the lab's camera twists stay below ~1.7 x the angular limit (measured in the namespace test);
    # 10 ms for the loop and the viewpoint's step.
    deceleration_s = 1.7 * viewpoint["control"]["max_angular_rad_s"] / robot["limits"]["joint_acceleration_rad_s2"]
    assert viewpoint["max_observation_gap_s"] + deceleration_s + 0.01 <= watchdog + 0.1


def test_systemd_unit_runs_as_its_user_with_an_environment_file_and_restarts() -> None:
    unit = (DEPLOY / "systemd" / "laif-launch@.service").read_text()
    for line in (
        "User=laif",
        "EnvironmentFile=-/etc/laif/laif.env",
        "Restart=on-failure",
        "StateDirectory=laif",
        '--host "$LAIF_HOST"',
        "KillMode=mixed",
    ):
        assert line in unit
    env = (DEPLOY / "systemd" / "laif.env.example").read_text()
    assert "LAIF_HOST=" in env and "password" not in env.lower().replace("passwords live", "")


#: The identity (Zenoh user, certificate CN, credential file) and so the systemd unit of each entry of lab.toml.
LAB_IDENTITIES = {
    "router": "router",
    "robot_bridge": "robot-bridge",
    "fusion": "fusion",
    "viewpoint": "viewpoint",
    "perception": "perception",
}
CREDENTIALS = "/etc/laif/credentials"


def unit_entries(path: Path) -> dict[str, list[tuple[str, str]]]:
    """The ``key=value`` lines of a systemd unit by section, in order (keys may repeat)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] = []
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        key, _, value = line.partition("=")
        current.append((key.strip(), value.strip()))
    return sections


def values(entries: list[tuple[str, str]], key: str) -> list[str]:
    return [value for name, value in entries if name == key]


def test_every_lab_service_is_a_unit_of_its_own_user_loading_only_its_own_credential() -> None:
    lab = load_host_map(DEPLOY / "lab.toml")
    assert lab.env, "the lab map sets no environment to check in the units"
    every_credential = {f"{CREDENTIALS}/{identity}.json5" for identity in IDENTITIES} | {
        f"{CREDENTIALS}/router.json5",
        f"{CREDENTIALS}/passwords.txt",
    }
    users: dict[str, str] = {}
    for entry in lab.service:
        identity = LAB_IDENTITIES[entry.name]
        unit = DEPLOY / "systemd" / f"laif-{identity}.service"
        text = unit.read_text()
        service = unit_entries(unit)["Service"]
        [user] = values(service, "User")
        assert user == f"laif-{identity}" and values(service, "Group") == [user]
        users[unit.name] = user
        own = (
            {f"router.json5:{CREDENTIALS}/router.json5", f"passwords.txt:{CREDENTIALS}/passwords.txt"}
            if entry.name == "router"
            else {f"zenoh.json5:{CREDENTIALS}/{identity}.json5"}
        )
        assert set(values(service, "LoadCredential")) == own, unit.name
        # No other identity's credential is named anywhere in the unit, nor a folder of everyone's secrets.
        others = every_credential - {credential.split(":", 1)[1] for credential in own}
        assert [path for path in others if path in text] == [], unit.name
        assert "/etc/laif/secrets" not in text and "SupplementaryGroups=laif" not in text
        # It runs the map's entry, and that reads the credential this unit loads, where systemd puts it.
        [exec_start] = values(service, "ExecStart")
        argv = shlex.split(exec_start)
        assert argv[:3] == ["/opt/laif/.venv/bin/python", "-m", "laif"]
        assert entry.command is not None and entry.command[0] == "laif"
        config = ["--config", f"/opt/laif/deploy/{entry.config.as_posix()}"] if entry.config is not None else []
        assert argv[3:] == [*entry.command[1:], *entry.args, *config], unit.name
        runtime = f"/run/credentials/{unit.name}/"
        if entry.name == "router":
            assert argv[argv.index("--config") + 1] == runtime + "router.json5"
            assert ROUTER_UNIT == unit.name and ROUTER_CREDENTIALS_DIR + "/" == runtime  # where it names passwords.txt
        else:
            assert entry.config is not None
            settings = tomllib.loads((DEPLOY / entry.config).read_text())
            assert settings["zenoh"]["config_file"] == runtime + "zenoh.json5", unit.name
        # The map's restart policy and environment; hardening.
        assert values(service, "Restart") == [entry.policy(lab.defaults).restart], unit.name
        environment = " ".join(values(service, "Environment"))
        assert all(f"{key}={value}" in environment.split() for key, value in lab.env.items()), unit.name
        for key, value in (
            ("NoNewPrivileges", "true"),
            ("ProtectProc", "invisible"),
            ("ProtectSystem", "strict"),
            ("ProtectHome", "true"),
            ("KillMode", "mixed"),
        ):
            assert values(service, key) == [value], (unit.name, key)
    assert len(set(users.values())) == len(users) == len(lab.service)  # one user per service


def test_no_secret_in_the_repository_templates() -> None:
    for template in (DEPLOY / "lab" / "zenoh").glob("*.json5"):
        text = template.read_text()
        assert "${LAIF_SECRETS}" in text
        assert "BEGIN" not in text  # no key or certificate material
    client = (DEPLOY / "lab" / "zenoh" / "client.json5").read_text()
    assert 'password: "${PASSWORD}"' in client


# -- the lab link's kernel settings ---------------------------------------------------------------


def test_both_lab_machines_reset_a_tcp_connection_unacknowledged_for_half_the_liveliness_target() -> None:
    """Without it a cut link's session lingers until TCP gives up (about 15 min) or the repair (deploy/README.md)."""
    settings = read_sysctl_conf(LAB_LINK_SYSCTL)
    assert "net.ipv4.tcp_retries2" in settings, f"{LAB_LINK_SYSCTL} must set net.ipv4.tcp_retries2"
    # The other half: room for a retransmission timeout above its 200 ms minimum and for the session's close.
    assert tcp_give_up_s(settings["net.ipv4.tcp_retries2"]) <= LIVELINESS_LOST_TARGET_S / 2
    assert f"deploy/lab/sysctl/{LAB_LINK_SYSCTL.name}" in (DEPLOY / "README.md").read_text()


def _template(name: str) -> zenoh.Config:
    return zenoh.Config.from_json5(render((TEMPLATES / name).read_text(), "/secrets", "perception", "password"))


def test_a_client_sends_a_fresh_syn_soon_enough_after_a_repair_for_the_data_back_target() -> None:
    """A cut loses each connection attempt's SYN; the kernel retries it after 1 s, then later and later."""
    client = _template("client.json5")
    open_timeout_ms = json.loads(client.get_json("transport/unicast/open_timeout"))
    retry_ms = json.loads(client.get_json("connect/retry"))["period_max_ms"]
    # The longest wait for a SYN: from an attempt's retry at 1 s to the next attempt's first SYN.
    longest_gap_s = (open_timeout_ms - 1000 + retry_ms) / 1000
    # The rest: the TLS and Zenoh handshakes and the first observation (0.1 to 1.6 s measured in all).
    assert longest_gap_s <= DATA_BACK_TARGET_S - 1.0, (open_timeout_ms, retry_ms)


@pytest.mark.parametrize("name", ["client.json5", "router.json5"])
def test_the_templates_lease_is_the_one_every_laif_process_sets(name: str) -> None:
    assert json.loads(_template(name).get_json("transport/link/tx/lease")) == LEASE_MS


def test_the_tcp_give_up_time_is_the_kernels_model() -> None:
    # Documentation/networking/ip-sysctl.rst: "The default value of 15 yields a hypothetical timeout of 924.6 s".
    assert tcp_retries2_timeout_s(15) == pytest.approx(924.6)
    # Counted from the first retransmission and checked when the timer fires. In the fault bench's cut (every
    # frame lost, RTO 204 ms) perception's token went 1.5 to 1.7 s after the cut with 1, 3.2 to 3.3 s with 2.
    assert [tcp_give_up_s(n) for n in (1, 2, 3)] == pytest.approx([1.4, 3.0, 6.2])
    assert tcp_give_up_s(1, rto_ms=300) == pytest.approx(0.9)  # a slower link: one retransmission, then the reset


@pytest.mark.parametrize(
    "line, message",
    [
        ("net.ipv4.tcp_retries2 = two", "setting net.ipv4.tcp_retries2 = 'two' is not an integer"),
        ("net.ipv4.tcp_retries2 = 0", "setting net.ipv4.tcp_retries2 = 0 is outside 1..255"),
        ("net.ipv4.tcp_retries = 2", "unknown setting 'net.ipv4.tcp_retries'"),
        ("net.ipv4.tcp_retries2", "expected 'setting = value'"),
    ],
)
def test_a_bad_sysctl_line_is_refused_naming_the_file_line_setting_and_value(
    tmp_path: Path, line: str, message: str
) -> None:
    path = tmp_path / "link.conf"
    path.write_text(f"# the lab link\n\n{line}\n")
    with pytest.raises(SettingsError) as error:
        read_sysctl_conf(path)
    assert f"{path}:3: {message}" in str(error.value)


def test_sysctl_files_accept_slashes_and_comments(tmp_path: Path) -> None:
    path = tmp_path / "link.conf"
    path.write_text("; a comment\nnet/ipv4/tcp_retries2=3\n")
    assert read_sysctl_conf(path) == {"net.ipv4.tcp_retries2": 3}
    with pytest.raises(SettingsError, match="missing.conf"):
        read_sysctl_conf(tmp_path / "missing.conf")


# -- the fault benchmark's lab ------------------------------------------------------------------


def test_laif_bench_faults_runs_the_fault_scenarios() -> None:
    from laif.bench.cli import SUITES

    assert importlib.import_module(SUITES["faults"]).run is report.run


def test_the_bench_lab_settings_are_the_lab_files_with_the_simulated_hardware() -> None:
    fusion = service_settings("fusion", {"store_dir": "/tmp/x"})
    lab = tomllib.loads((DEPLOY / "lab" / "fusion.toml").read_text())
    assert fusion["store_dir"] == "/tmp/x" and fusion["cameras"][0]["name"] == "cam0"
    assert fusion["zenoh"] == lab["zenoh"]
    robot = service_settings("robot_bridge", {})
    assert (
        robot["backend"]["type"] == "sim"
        and robot["limits"] == tomllib.loads((DEPLOY / "lab" / "robot_bridge.toml").read_text())["limits"]
    )


def test_netns_probe_says_why_not(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(namespaces.shutil, "which", lambda _name: None)
    assert "iproute2" in (namespaces.netns_unavailable_reason() or "")
    monkeypatch.setattr(namespaces.shutil, "which", lambda _name: "/usr/sbin/ip")
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "root" in (namespaces.netns_unavailable_reason() or "")
