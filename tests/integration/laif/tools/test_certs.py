"""``laif certs``: the lab's CA, certificates, passwords and one self-contained credential per identity."""

from __future__ import annotations

import base64
import json
import stat
from pathlib import Path

import pytest
import zenoh

from laif.tools.certs import IDENTITIES, read_passwords

pytest.importorskip("cryptography")


# -- laif certs --------------------------------------------------------------------------------------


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
        [f"{identity}.json5" for identity in IDENTITIES] + ["router.json5", "passwords.txt"]
    )
    for path in folder.iterdir():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path.name
    passwords = read_passwords(secrets / "passwords.txt")

    def b64(name: str) -> str:
        return base64.b64encode((secrets / name).read_bytes()).decode()

    material = {
        name: b64(name)
        for name in [
            "ca.key",
            "router.key",
            "router.pem",
            *(f"{i}.{ext}" for i in IDENTITIES for ext in ("key", "pem")),
        ]
    }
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
