"""The two-machine lab deployment's files: host map, settings, certificates, Zenoh security (on loopback).

The multi-host behaviour (a real network boundary in Linux namespaces) is in
``test_lab_netns.py``; these checks need no privileges and run anywhere.
"""

from __future__ import annotations

import base64
import json
import os
import random
import shlex
import shutil
import stat
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from laif.bench import faults
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, free_loopback_endpoint, open_session
from laif.common.errors import LaifError, SettingsError
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    RepetitionEvent,
    RobotCommand,
    RobotState,
    ServiceStatus,
)
from laif.common.service import load_settings, run_service
from laif.services.fusion.service import FusionService, FusionSettings
from laif.tools.certs import IDENTITIES, ROUTER_CREDENTIALS_DIR, ROUTER_UNIT, generate, read_passwords
from laif.tools.launch import Launcher, load_host_map

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
pytest.importorskip("cryptography")


# -- the host map and the services' settings -----------------------------------------------------


def test_the_lab_map_runs_the_router_as_its_own_process_on_the_robot_pc() -> None:
    lab = load_host_map(DEPLOY / "lab.toml")
    assert lab.hosts() == ["gpu-box", "robot-pc"]
    assert {e.name: e.host for e in lab.service} == {
        "router": "robot-pc", "robot_bridge": "robot-pc", "fusion": "robot-pc", "viewpoint": "robot-pc",
        "perception": "gpu-box"}
    assert lab.router is None  # not the launcher's in-process router: a process that can restart on its own
    router = next(e for e in lab.service if e.name == "router")
    assert router.command is not None and router.command[:2] == ["laif", "router"]
    assert "--config" in router.command and router.policy(lab.defaults).restart == "always"
    assert router.command[router.command.index("--alive") + 1] == keys.ALIVE.key(lab.cell or "", service="router")
    robot_pc = Launcher(DEPLOY / "lab.toml", host="robot-pc")
    assert sorted(robot_pc.processes) == ["fusion", "robot_bridge", "router", "viewpoint"]
    assert sorted(Launcher(DEPLOY / "lab.toml", host="gpu-box").processes) == ["perception"]
    perception = next(e for e in lab.service if e.name == "perception")
    assert perception.policy(lab.defaults).fail_fast is False  # waits for the robot PC's router
    # The router's config is its unit's credential (no launcher watches the lab's liveliness: systemd runs it).
    assert router.command[router.command.index("--config") + 1] == f"{ROUTER_CREDENTIALS_DIR}/router.json5"
    assert lab.zenoh is None


@pytest.mark.parametrize("name, model_path, service", [
    ("robot_bridge", "laif.services.robot_bridge.config:RobotBridgeSettings", "robot-bridge"),
    ("fusion", "laif.services.fusion.service:FusionSettings", "fusion"),
    ("viewpoint", "laif.services.viewpoint.service:ViewpointServiceSettings", "viewpoint"),
    ("perception", "laif.services.perception.settings:PerceptionSettings", "perception"),
])
def test_every_lab_settings_file_loads_and_uses_its_own_identity(name: str, model_path: str, service: str) -> None:
    import importlib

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
    deceleration_s = 1.7 * viewpoint["control"]["max_angular_rad_s"] / robot["limits"]["joint_acceleration"]
    assert viewpoint["max_observation_gap_s"] + deceleration_s + 0.01 <= watchdog + 0.1


def test_systemd_unit_runs_as_its_user_with_an_environment_file_and_restarts() -> None:
    unit = (DEPLOY / "systemd" / "laif-launch@.service").read_text()
    for line in ("User=laif", "EnvironmentFile=-/etc/laif/laif.env", "Restart=on-failure", "StateDirectory=laif",
                 "--host \"$LAIF_HOST\"", "KillMode=mixed"):
        assert line in unit
    env = (DEPLOY / "systemd" / "laif.env.example").read_text()
    assert "LAIF_HOST=" in env and "password" not in env.lower().replace("passwords live", "")


#: The identity (Zenoh user, certificate CN, credential file) and so the systemd unit of each entry of lab.toml.
LAB_IDENTITIES = {"router": "router", "robot_bridge": "robot-bridge", "fusion": "fusion", "viewpoint": "viewpoint",
                  "perception": "perception"}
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
    every_credential = {f"{CREDENTIALS}/{identity}.json5" for identity in IDENTITIES} | {
        f"{CREDENTIALS}/router.json5", f"{CREDENTIALS}/passwords.txt"}
    users: dict[str, str] = {}
    for entry in lab.service:
        identity = LAB_IDENTITIES[entry.name]
        unit = DEPLOY / "systemd" / f"laif-{identity}.service"
        text = unit.read_text()
        service = unit_entries(unit)["Service"]
        [user] = values(service, "User")
        assert user == f"laif-{identity}" and values(service, "Group") == [user]
        users[unit.name] = user
        own = ({f"router.json5:{CREDENTIALS}/router.json5", f"passwords.txt:{CREDENTIALS}/passwords.txt"}
               if entry.name == "router" else {f"zenoh.json5:{CREDENTIALS}/{identity}.json5"})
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
        for key, value in (("NoNewPrivileges", "true"), ("ProtectProc", "invisible"), ("ProtectSystem", "strict"),
                           ("ProtectHome", "true"), ("KillMode", "mixed")):
            assert values(service, key) == [value], (unit.name, key)
    assert len(set(users.values())) == len(users) == len(lab.service)  # one user per service


def test_the_systemd_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("no systemd-analyze")
    names = []
    for unit in sorted((DEPLOY / "systemd").glob("*.service")):
        name = unit.name.replace("@.service", "@sim.service")
        # The venv's interpreter, which exists here, in place of the lab's /opt/laif one.
        (tmp_path / name).write_text(unit.read_text().replace("/opt/laif/.venv/bin/python", sys.executable))
        names.append(name)
    result = subprocess.run([analyze, "verify", "--man=no", *names], cwd=tmp_path, capture_output=True, text=True,
                            timeout=60)
    output = (result.stdout + result.stderr).splitlines()
    problems = [line for line in output if "laif-" in line]  # unknown keys, bad values, wrong sections...
    assert problems == [], "\n".join(output)


def test_no_secret_in_the_repository_templates() -> None:
    for template in (DEPLOY / "lab" / "zenoh").glob("*.json5"):
        text = template.read_text()
        assert "${LAIF_SECRETS}" in text
        assert "BEGIN" not in text  # no key or certificate material
    client = (DEPLOY / "lab" / "zenoh" / "client.json5").read_text()
    assert 'password: "${PASSWORD}"' in client


# -- laif certs --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("lab") / "secrets"
    # The router's credential names its dictionary in the folder it is read from (here: credentials/ itself).
    generate(out, router_names=["robot-pc", "localhost"], router_addresses=["127.0.0.1", "192.168.1.2"],
             router_credentials_dir=str(out / "credentials"))
    return out


def test_certs_writes_a_ca_certificates_passwords_and_configs_privately(secrets: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    assert stat.S_IMODE(secrets.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((secrets / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((secrets / "router.pem").read_bytes())
    router.verify_directly_issued_by(ca)
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(names.get_values_for_type(x509.DNSName)) == {"robot-pc", "localhost"}
    assert {str(ip) for ip in names.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "192.168.1.2"}
    passwords = read_passwords(secrets / "passwords.txt")
    assert set(passwords) == set(IDENTITIES) and len(set(passwords.values())) == len(IDENTITIES)
    for identity in IDENTITIES:
        cert = x509.load_pem_x509_certificate((secrets / f"{identity}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == identity
        for private in (secrets / f"{identity}.key", secrets / "zenoh" / f"{identity}.json5"):
            assert stat.S_IMODE(private.stat().st_mode) == 0o600
        config = (secrets / "zenoh" / f"{identity}.json5").read_text()
        assert "${" not in config and passwords[identity] in config
        zenoh.Config.from_file(str(secrets / "zenoh" / f"{identity}.json5"))
    router_config = (secrets / "zenoh" / "router.json5").read_text()
    assert "${" not in router_config and not any(p in router_config for p in passwords.values())
    zenoh.Config.from_file(str(secrets / "zenoh" / "router.json5"))


def test_certs_writes_one_private_self_contained_credential_per_identity(secrets: Path) -> None:
    folder = secrets / "credentials"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert sorted(path.name for path in folder.iterdir()) == sorted(
        [f"{identity}.json5" for identity in IDENTITIES] + ["router.json5", "passwords.txt"])
    for path in folder.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path.name
    passwords = read_passwords(secrets / "passwords.txt")

    def b64(name: str) -> str:
        return base64.b64encode((secrets / name).read_bytes()).decode()

    material = {name: b64(name) for name in ["ca.key", "router.key", "router.pem",
                                             *(f"{i}.{ext}" for i in IDENTITIES for ext in ("key", "pem"))]}
    for identity in IDENTITIES:
        path = folder / f"{identity}.json5"
        text = path.read_text()
        own = {f"{identity}.key", f"{identity}.pem"}
        # Its own certificate, key and password and the CA, inline; nothing of any other identity.
        assert all(material[name] in text for name in own) and b64("ca.pem") in text
        assert [name for name, value in material.items() if name not in own and value in text] == []
        assert passwords[identity] in text
        assert [user for user, password in passwords.items() if user != identity and password in text] == []
        assert "${" not in text and str(secrets) not in text  # it refers to no other file
        config = zenoh.Config.from_file(str(path))
        assert json.loads(config.get_json("transport/auth/usrpwd/user")) == identity
        tls = json.loads(config.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True and tls["connect_private_key"] is tls["root_ca_certificate"] is None
    router = (folder / "router.json5").read_text()
    assert all(material[name] in router for name in ("router.key", "router.pem")) and b64("ca.pem") in router
    assert [name for name, value in material.items() if value in router] == ["router.key", "router.pem"]
    assert not any(password in router for password in passwords.values())
    config = zenoh.Config.from_file(str(folder / "router.json5"))
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == str(folder / "passwords.txt")
    assert (folder / "passwords.txt").read_bytes() == (secrets / "passwords.txt").read_bytes()


def test_the_router_admits_the_operator_only_on_the_robot_pc_or_with_its_own_certificate(secrets: Path) -> None:
    """Every subject is a user AND where it may connect from: the router host's loopback, or its own certificate."""
    for path in (secrets / "zenoh" / "router.json5", secrets / "credentials" / "router.json5"):
        acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        subjects = {subject["id"]: subject for subject in acl["subjects"]}
        where: dict[str, set[str]] = {}
        for subject in subjects.values():
            [user] = subject["usernames"]  # never a subject without a user (a wildcard)
            assert not subject["zids"] and not subject["link_protocols"], subject
            if subject["interfaces"] is not None:
                assert subject["interfaces"] == ["lo"] and subject["cert_common_names"] is None, subject
                where.setdefault(user, set()).add("loopback")
            else:
                assert subject["cert_common_names"] == [user], subject  # a password alone is nobody
                where.setdefault(user, set()).add("own certificate")
        assert where == {"robot-bridge": {"loopback"}, "fusion": {"loopback"}, "viewpoint": {"loopback"},
                         "perception": {"own certificate"}, "operator": {"loopback", "own certificate"},
                         "monitor": {"loopback", "own certificate"}}
        rules: dict[str, set[str]] = {}
        for policy in acl["policies"]:
            for subject_id in policy["subjects"]:
                rules.setdefault(subjects[subject_id]["usernames"][0], set()).update(policy["rules"])

        def holders(rule: str) -> set[str]:
            return {user for user, granted in rules.items() if rule in granted}

        assert holders("command-robot") == holders("command-fusion") == {"operator"}
        assert holders("publish-twist") == {"viewpoint"}
        # Both ways in of the operator get the same rules (one policy).
        assert [set(policy["subjects"]) for policy in acl["policies"] if "command-robot" in policy["rules"]] == [
            {"operator-local", "operator-cert"}]


def test_certs_again_keeps_the_ca_and_the_passwords(secrets: Path, tmp_path: Path) -> None:
    out = tmp_path / "again"
    generate(out, identities=["operator"])
    ca, passwords = (out / "ca.pem").read_bytes(), read_passwords(out / "passwords.txt")
    generate(out, identities=["operator", "fusion"])
    assert (out / "ca.pem").read_bytes() == ca
    assert read_passwords(out / "passwords.txt")["operator"] == passwords["operator"]
    assert passwords["operator"] in (out / "credentials" / "operator.json5").read_text()
    # By default the router's credential names its dictionary where laif-router.service gets it from systemd.
    config = zenoh.Config.from_file(str(out / "credentials" / "router.json5"))
    assert json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")) == \
        f"/run/credentials/{ROUTER_UNIT}/passwords.txt"
    assert (DEPLOY / "systemd" / ROUTER_UNIT).is_file()
    # A template referring to a file a credential cannot carry is refused, not half rendered.
    templates = tmp_path / "templates"
    templates.mkdir()
    (templates / "router.json5").write_text((DEPLOY / "lab" / "zenoh" / "router.json5").read_text())
    before = (out / "credentials" / "operator.json5").read_bytes()
    for template in ('{ plugins_loading: { search_dirs: ["${LAIF_SECRETS}/plugins"] } }',
                     '{ transport: { link: { tls: { root_ca_certificate: "${LAIF_SECRETS}/ca.pem" } } },'
                     '  metadata: { file: "${LAIF_SECRETS}/notes.txt" } }'):
        (templates / "client.json5").write_text(template)
        with pytest.raises(SettingsError, match="credential cannot"):
            generate(out, identities=["operator"], templates=templates)
        assert (out / "credentials" / "operator.json5").read_bytes() == before
    with pytest.raises(SettingsError, match="not an IP address"):
        generate(out, router_addresses=["robot-pc"])


# -- authentication and access control, on loopback ------------------------------------------------


@pytest.fixture(scope="module")
def secure_router(secrets: Path) -> Iterator[tuple[str, str]]:
    """The lab's router config (mTLS, passwords, access control) on two free loopback ports."""
    tcp = free_loopback_endpoint()
    tls = "tls/" + free_loopback_endpoint().split("/", 1)[1]
    # What a lab installs: the router's self-contained credential (its dictionary next to it).
    settings = ZenohSettings(mode="router", connect=[], listen=[tcp, tls],
                             config_file=secrets / "credentials" / "router.json5")
    with open_session(settings):
        yield tcp, tls


def client(secrets: Path, identity: str, endpoint: str) -> ZenohSettings:
    """A client with the identity's credential, the one file its service gets."""
    return ZenohSettings(mode="client", connect=[endpoint], config_file=secrets / "credentials" / f"{identity}.json5")


def twist(sender: str) -> CameraTwistCommand:
    return CameraTwistCommand(stamp_ns=time.time_ns(), frame_id="base", linear_m_s=(0.0, 0.0, 0.0),
                              angular_rad_s=(0.0, 0.0, 0.1), sender=sender)


def test_only_the_viewpoint_sends_twists_and_only_the_operator_commands_the_robot(
        secrets: Path, secure_router: tuple[str, str]) -> None:
    tcp, tls = secure_router
    cell = "acltest"
    received: list[CameraTwistCommand] = []
    with open_session(client(secrets, "robot-bridge", tcp)) as robot, Bus(robot, cell) as robot_bus:
        robot_bus.subscribe(keys.TWIST.key(cell), CameraTwistCommand, received.append)
        robot_bus.queryable(keys.ROBOT_COMMAND.key(cell), RobotCommand,
                            lambda _c, _s: CommandReply(stamp_ns=time.time_ns(), ok=True))
        time.sleep(0.3)
        outcomes = {}
        for identity, endpoint in (("viewpoint", tcp), ("perception", tls), ("fusion", tcp), ("operator", tcp),
                                   ("perception", tcp)):
            with open_session(client(secrets, identity, endpoint)) as session, Bus(session, cell) as bus:
                publisher = bus.publisher(keys.TWIST.key(cell))
                time.sleep(0.2)
                for _ in range(5):
                    publisher.put(twist(f"{identity}-{endpoint[:3]}"))
                time.sleep(0.3)
                request = RobotCommand(stamp_ns=time.time_ns(), action="stop")
                replies = list(session.get(keys.ROBOT_COMMAND.key(cell), payload=request.encode(), timeout=0.5))
                outcomes[f"{identity}-{endpoint[:3]}"] = (sum(t.sender == f"{identity}-{endpoint[:3]}"
                                                              for t in received),
                                                          sum(r.ok is not None for r in replies))
    assert outcomes == {"viewpoint-tcp": (5, 0), "perception-tls": (0, 0), "fusion-tcp": (0, 0),
                        "operator-tcp": (0, 1),
                        # perception without its certificate (not over TLS) is nobody: nothing at all.
                        "perception-tcp": (0, 0)}


def test_clients_without_credentials_or_certificate_cannot_connect(
        secrets: Path, secure_router: tuple[str, str]) -> None:
    tcp, tls = secure_router
    for identity, endpoint, password, certificate in ((None, tcp, True, True), (None, tls, True, True),
                                                      ("perception", tls, False, True),
                                                      ("perception", tls, True, False)):
        with pytest.raises(zenoh.ZError):
            zenoh.open(faults._client_config(secrets, identity, endpoint, password, certificate))
    wrong = faults._client_config(secrets, "viewpoint", tcp)
    wrong.insert_json5("transport/auth/usrpwd/password", '"not-the-password"')
    with pytest.raises(zenoh.ZError):
        zenoh.open(wrong)


def test_perception_publishes_observations_and_reads_the_robot_state(
        secrets: Path, secure_router: tuple[str, str]) -> None:
    tcp, tls = secure_router
    cell = "acltest2"
    states: list[RobotState] = []
    with open_session(client(secrets, "perception", tls)) as gpu, Bus(gpu, cell) as gpu_bus, \
            open_session(client(secrets, "robot-bridge", tcp)) as robot, Bus(robot, cell) as robot_bus:
        gpu_bus.subscribe(keys.ROBOT_STATE.key(cell), RobotState, states.append)
        publisher = robot_bus.publisher(keys.ROBOT_STATE.key(cell))
        time.sleep(0.3)
        for _ in range(3):
            publisher.put(RobotState(stamp_ns=time.time_ns(), frame_id="base", joint_positions_rad=(0.0,) * 6,
                                     joint_velocities_rad_s=(0.0,) * 6, camera_position_m=(0.3, 0.1, 0.5),
                                     camera_quat_wxyz=(1.0, 0.0, 0.0, 0.0), mode="idle"))
        time.sleep(0.3)
    assert len(states) == 3


# -- fusion: an interrupted repetition, the clock offset ---------------------------------------------


def run_fusion(settings: FusionSettings) -> tuple[threading.Event, threading.Thread, list[int]]:
    stop, codes = threading.Event(), []
    thread = threading.Thread(target=lambda: codes.append(run_service(FusionService, settings, stop)))
    thread.start()
    return stop, thread, codes


def test_a_restarted_fusion_reports_the_interrupted_repetition_aborted(tmp_path: Path, open_bus) -> None:  # type: ignore[no-untyped-def]
    store = tmp_path / "models"
    store.mkdir()
    # What a fusion process killed during repetition 4 leaves behind.
    (store / ".running-curve.json").write_text(json.dumps({"skill": "curve", "repetition": 4, "pid": 999999}))
    bus = open_bus("marker")
    events: list[RepetitionEvent] = []
    bus.subscribe(keys.REPETITION_EVENT.key("marker"), RepetitionEvent, events.append)
    settings = FusionSettings(cell="marker", skill="curve", store_dir=store,
                              zenoh=ZenohSettings(mode="client", connect=[open_bus.endpoint]))
    time.sleep(0.2)
    stop, thread, codes = run_fusion(settings)
    try:
        deadline = time.monotonic() + 10.0
        while not events and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [(e.repetition, e.event) for e in events] == [(4, "aborted")]
        assert "interrupted" in events[0].reason
        assert not (store / ".running-curve.json").exists()
        [status] = bus.query(keys.STATUS.key("marker", service="fusion"), ServiceStatus)
        assert status.details["interrupted_repetitions"] == [4]
    finally:
        stop.set()
        thread.join(timeout=10.0)
    assert codes == [0]


@pytest.fixture()
def open_bus(zenoh_endpoint: str, open_bus):  # type: ignore[no-untyped-def]
    """conftest's open_bus, also telling its router's endpoint."""
    open_bus.endpoint = zenoh_endpoint
    return open_bus


def test_fusion_measures_the_clock_offset_of_a_probed_service(tmp_path: Path, open_bus) -> None:  # type: ignore[no-untyped-def]
    bus = open_bus("clock")
    offset_ns = 40_000_000  # the other host's clock is 40 ms ahead

    def status(_request: object, _selector: object) -> ServiceStatus:
        return ServiceStatus(stamp_ns=time.time_ns() + offset_ns, service="perception", version="x",
                             state="running", uptime_s=1.0)

    bus.queryable(keys.STATUS.key("clock", service="perception"), None, status)
    settings = FusionSettings(cell="clock", skill="curve", store_dir=tmp_path / "models",
                              zenoh=ZenohSettings(mode="client", connect=[open_bus.endpoint]),
                              clock_probe=["perception"], clock_probe_interval_s=0.2, max_clock_offset_ms=5.0)
    stop, thread, codes = run_fusion(settings)
    try:
        deadline = time.monotonic() + 10.0
        offsets: dict = {}
        while time.monotonic() < deadline:
            try:
                [reply] = bus.query(keys.STATUS.key("clock", service="fusion"), ServiceStatus, timeout_s=1.0)
            except LaifError:
                continue
            offsets = reply.details["clock_offsets"].get("perception", {})
            if offsets.get("probes", 0) >= 3:
                break
            time.sleep(0.2)
        assert abs(offsets["offset_ms"] - 40.0) <= offsets["uncertainty_ms"] + 1.0
        assert reply.counters.get("clock_offset_exceeded", 0) >= 1  # 40 ms > max_clock_offset_ms: logged
    finally:
        stop.set()
        thread.join(timeout=10.0)
    assert codes == [0]


# -- the fuzzer's inputs -----------------------------------------------------------------------------


def test_fuzz_payloads_are_never_messages_the_pipeline_would_act_on() -> None:
    rng = random.Random(1)
    examples = faults._valid_examples("lab1")
    for kind in faults.MODELS:
        refused_commands = 0
        for _ in range(400):
            payload = faults.hostile(kind, examples[kind], rng, rng.random() < 0.01, "demonstration")
            try:
                message = faults.MODELS[kind].decode(payload)
            except LaifError:
                continue
            # Valid messages only where they must be refused by the receiver.
            assert kind in ("robot_command", "repetition_command"), (kind, payload[:200])
            if kind == "robot_command":
                assert max(abs(q) for q in message.joint_positions_rad) > 6.23  # inside the limit margin
            else:
                assert message.skill != "demonstration" and message.action != "start"
            refused_commands += 1
        assert refused_commands < 400


def test_bench_suite_faults_is_registered() -> None:
    from laif.bench.cli import SUITES

    assert SUITES["faults"] == "laif.bench.faults"
    assert callable(faults.run)


def test_the_bench_lab_settings_are_the_lab_files_with_the_simulated_hardware() -> None:
    fusion = faults.service_settings("fusion", {"store_dir": "/tmp/x"})
    lab = tomllib.loads((DEPLOY / "lab" / "fusion.toml").read_text())
    assert fusion["store_dir"] == "/tmp/x" and fusion["cameras"][0]["name"] == "cam0"
    assert fusion["zenoh"] == lab["zenoh"]
    robot = faults.service_settings("robot_bridge", {})
    assert robot["backend"]["type"] == "sim" and robot["limits"] == tomllib.loads(
        (DEPLOY / "lab" / "robot_bridge.toml").read_text())["limits"]


def test_netns_probe_says_why_not(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(faults.shutil, "which", lambda _name: None)
    assert "iproute2" in (faults.netns_unavailable_reason() or "")
    monkeypatch.setattr(faults.shutil, "which", lambda _name: "/usr/sbin/ip")
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert "root" in (faults.netns_unavailable_reason() or "")


# -- viewpoint: the arrival-gap timeout that bounds the motion after a lost link ---------------------


def test_viewpoint_zeroes_its_twist_when_observations_stop_arriving(open_bus) -> None:  # type: ignore[no-untyped-def]
    import numpy as np

    from laif.common.covariance import CovarianceSettings, project
    from laif.common.geometry import look_at_rotation, matrix_to_quat_wxyz
    from laif.common.messages import CameraIntrinsics, FingertipObservation
    from laif.common.settings import DmpSettings
    from laif.services.fusion.repetition import train
    from laif.services.viewpoint.service import ViewpointService, ViewpointServiceSettings
    from laif.common.scene import PIVOT_M, TablePath

    cell = "gaptest"
    pivot = np.array(PIVOT_M)
    position = pivot + np.array([-0.3, -0.25, 0.4])
    rotation = look_at_rotation(position, pivot)
    point_c = rotation.T @ (pivot + np.array([0.03, 0.01, 0.01]) - position)
    u, v = project(point_c, CovarianceSettings().intrinsics)
    intrinsics = CameraIntrinsics(fx_px=533.895, fy_px=534.07, cx_px=632.69, cy_px=379.6325, width_px=1280,
                                  height_px=720)
    t = np.arange(1001) * 0.002
    record = train("curve", 1, 1, t, TablePath(duration_s=2.0).position(t),
                   np.broadcast_to(np.diag([4e-2, 1e-4, 1e-4]), (t.size, 3, 3)).copy(),
                   np.ones(t.size, dtype=bool), DmpSettings().config())
    bus = open_bus(cell)
    bus.queryable(keys.MODEL.key(cell, skill="curve", repetition=1), None, lambda _r, _s: record)
    twists: list[CameraTwistCommand] = []
    bus.subscribe(keys.TWIST.key(cell), CameraTwistCommand, twists.append)
    states, observations = bus.publisher(keys.ROBOT_STATE.key(cell)), bus.publisher(
        keys.FINGERTIP.key(cell, camera="camera"))
    events = bus.publisher(keys.REPETITION_EVENT.key(cell))
    settings = ViewpointServiceSettings(cell=cell, skill="curve", max_observation_gap_s=0.1,
                                        zenoh=ZenohSettings(mode="client", connect=[open_bus.endpoint]))
    stop, codes = threading.Event(), []
    thread = threading.Thread(target=lambda: codes.append(run_service(ViewpointService, settings, stop)))
    thread.start()

    def state() -> RobotState:
        return RobotState(stamp_ns=time.time_ns(), frame_id="base", joint_positions_rad=(0.0,) * 6,
                          joint_velocities_rad_s=(0.0,) * 6, camera_position_m=tuple(position),
                          camera_quat_wxyz=tuple(matrix_to_quat_wxyz(rotation)), mode="running")

    def observe() -> None:
        observations.put(FingertipObservation(stamp_ns=time.time_ns(), frame_id="camera", camera="camera", seq=1,
                                              hand_detected=True, pixel_uv_px=(float(u), float(v)),
                                              depth_m=float(point_c[2]), point_camera_m=tuple(point_c),
                                              intrinsics=intrinsics))

    def steering(seconds: float, with_observations: bool) -> list[CameraTwistCommand]:
        twists.clear()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if with_observations:
                observe()
            states.put(state())
            time.sleep(0.01)
        return list(twists)

    try:
        deadline = time.monotonic() + 10.0
        while not twists and time.monotonic() < deadline:
            states.put(state())
            time.sleep(0.05)
        events.put(RepetitionEvent(stamp_ns=time.time_ns(), skill="curve", repetition=2, event="started"))
        time.sleep(0.5)
        fed = steering(0.5, with_observations=True)
        assert any(np.linalg.norm(t.angular_rad_s) > 1e-3 for t in fed[-10:])
        # Observations stop (a cut link); the last one is only 0.15-0.25 s old, younger than max_observation_age_s
        # (0.3 s): the arrival gap, not the age, zeroes the twist.
        starved = steering(0.25, with_observations=False)
        late = [t for t in starved if t.stamp_ns > starved[0].stamp_ns + 150_000_000]
        assert late and all(t.angular_rad_s == (0.0, 0.0, 0.0) for t in late)
        [status] = bus.query(keys.STATUS.key(cell, service="viewpoint"), ServiceStatus)
        assert status.counters.get("observation_gap", 0) > 0 and status.details["observation_gap_s"] > 0.1
    finally:
        stop.set()
        thread.join(timeout=10.0)
    assert codes == [0]
