"""``laif certs`` without a router: running it again keeps the CA and the passwords, the router's ACL admits the
operator only as it should."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from laif.common.errors import SettingsError
from laif.tools.certs import ROUTER_UNIT, generate, read_passwords

DEPLOY = Path(__file__).resolve().parents[4] / "deploy"
pytest.importorskip("cryptography")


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
        assert where == {
            "robot-bridge": {"loopback"},
            "fusion": {"loopback"},
            "viewpoint": {"loopback"},
            "perception": {"own certificate"},
            "operator": {"loopback", "own certificate"},
            "monitor": {"loopback", "own certificate"},
        }
        rules: dict[str, set[str]] = {}
        for policy in acl["policies"]:
            for subject_id in policy["subjects"]:
                rules.setdefault(subjects[subject_id]["usernames"][0], set()).update(policy["rules"])

        def holders(rule: str, rules: dict[str, set[str]] = rules) -> set[str]:
            return {user for user, granted in rules.items() if rule in granted}

        assert holders("command-robot") == holders("command-fusion") == {"operator"}
        assert holders("publish-twist") == {"viewpoint"}
        # Both ways in of the operator get the same rules (one policy).
        assert [set(policy["subjects"]) for policy in acl["policies"] if "command-robot" in policy["rules"]] == [
            {"operator-local", "operator-cert"}
        ]


def test_certs_again_keeps_the_ca_and_the_passwords(tmp_path: Path) -> None:
    out = tmp_path / "again"
    generate(out, identities=["operator"])
    ca, passwords = (out / "ca.pem").read_bytes(), read_passwords(out / "passwords.txt")
    generate(out, identities=["operator", "fusion"])
    assert (out / "ca.pem").read_bytes() == ca
    assert read_passwords(out / "passwords.txt")["operator"] == passwords["operator"]
    assert passwords["operator"] in (out / "credentials" / "operator.json5").read_text()
    # By default the router's credential names its dictionary where laif-router.service gets it from systemd.
    config = zenoh.Config.from_file(str(out / "credentials" / "router.json5"))
    assert (
        json.loads(config.get_json("transport/auth/usrpwd/dictionary_file"))
        == f"/run/credentials/{ROUTER_UNIT}/passwords.txt"
    )
    assert (DEPLOY / "systemd" / ROUTER_UNIT).is_file()
    # A template referring to a file a credential cannot carry is refused, not half rendered.
    templates = tmp_path / "templates"
    templates.mkdir()
    (templates / "router.json5").write_text((DEPLOY / "lab" / "zenoh" / "router.json5").read_text())
    before = (out / "credentials" / "operator.json5").read_bytes()
    for template in (
        '{ plugins_loading: { search_dirs: ["${LAIF_SECRETS}/plugins"] } }',
        '{ transport: { link: { tls: { root_ca_certificate: "${LAIF_SECRETS}/ca.pem" } } },'
        '  metadata: { file: "${LAIF_SECRETS}/notes.txt" } }',
    ):
        (templates / "client.json5").write_text(template)
        with pytest.raises(SettingsError, match="credential cannot"):
            generate(out, identities=["operator"], templates=templates)
        assert (out / "credentials" / "operator.json5").read_bytes() == before
    with pytest.raises(SettingsError, match="not an IP address"):
        generate(out, router_addresses=["robot-pc"])
