"""``laif certs``: a test CA, TLS certificates, Zenoh passwords and the rendered Zenoh configs of a lab.

For tests and for bringing up a lab; a lab with its own PKI issues the same
files from it (see ``docs/lab.md``). Nothing this writes belongs in the
repository: the output folder holds private keys and passwords (files mode
0600, folders 0700).

Output (``--out DIR``)::

    ca.pem  ca.key                  the test CA (keep ca.key off the lab machines once done)
    router.pem  router.key          the router's server certificate: SAN = --router-name / --router-address
    <identity>.pem  <identity>.key  one client certificate per identity, CN = the identity
    passwords.txt                   the router's Zenoh user/password dictionary (user:password per line)
    credentials/<identity>.json5    what a lab installs: one self-contained file per identity, its only
                                    secret (its Zenoh client config with the CA, its own certificate and key
                                    inlined, its user and password), delivered to its service by systemd
                                    (LoadCredential=zenoh.json5:/etc/laif/credentials/<identity>.json5)
    credentials/router.json5        the router's config, self-contained the same way (its key and certificate)
    credentials/passwords.txt       the dictionary again, for the router's unit; router.json5 names it in
                                    --router-credentials-dir (default: laif-router.service's credentials folder)
    zenoh/router.json5              the router's Zenoh config referring to the files above by path
    zenoh/<identity>.json5          each identity's client config referring to its files by path

The Zenoh configs are rendered from the templates in ``deploy/lab/zenoh/``
(``router.json5`` and ``client.json5``): ``${IDENTITY}`` and ``${PASSWORD}``
become the identity and its password; in ``zenoh/``, ``${LAIF_SECRETS}`` becomes
the output folder (or ``--secrets-path``, where the folder will live); in
``credentials/``, each ``key: "${LAIF_SECRETS}/file"`` of a certificate or key
becomes ``key_base64: "<the file, base64>"`` and the dictionary is named in
``--router-credentials-dir``, so that no credential refers to another file.
Running the command again keeps an existing CA, keys and passwords (so certificates
already copied to the other machine stay valid) unless ``--force``.
"""

from __future__ import annotations

import argparse
import base64
import datetime
import ipaddress
import json
import os
import re
import secrets
from collections.abc import Iterable
from pathlib import Path

from laif.common.errors import SettingsError
from laif.deploy import DEPLOY

#: The identities of a lab: the four services, the operator (robot and repetition commands, monitoring)
#: and the launchers' liveliness/status watcher. Each is a Zenoh user and a certificate CN.
IDENTITIES = ("robot-bridge", "fusion", "viewpoint", "perception", "operator", "monitor")
TEMPLATES = DEPLOY / "lab" / "zenoh"
SECRETS_PLACEHOLDER = "${LAIF_SECRETS}"
#: Where systemd puts the credentials of the router's unit (deploy/systemd/laif-router.service): its
#: $CREDENTIALS_DIRECTORY. The router's credential names its password dictionary there.
ROUTER_UNIT = "laif-router.service"
ROUTER_CREDENTIALS_DIR = f"/run/credentials/{ROUTER_UNIT}"
#: Template keys naming a certificate or key file that a credential carries inline (Zenoh's ``<key>_base64``).
INLINE_KEYS = (
    "root_ca_certificate",
    "listen_private_key",
    "listen_certificate",
    "connect_private_key",
    "connect_certificate",
)
_FILE_REFERENCE = re.compile(r'\b([A-Za-z_]+)(\s*:\s*)"\$\{LAIF_SECRETS\}/([^"$]+)"')
DEFAULT_DAYS = 825
CA_NAME = "LAIF lab test CA"


def _require_cryptography():  # type: ignore[no-untyped-def]
    try:
        from cryptography import x509
    except ImportError:
        raise SettingsError("laif certs needs the 'cryptography' package: pip install 'laif[lab]'") from None
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    os.chmod(path, 0o600)


def _new_key(out: Path, name: str, force: bool):  # type: ignore[no-untyped-def]
    x509, hashes, serialization, ec, _eku, _oid = _require_cryptography()
    path = out / f"{name}.key"
    if path.exists() and not force:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        return key, False
    key = ec.generate_private_key(ec.SECP256R1())
    _write_private(
        path,
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
    )
    return key, True


def _name(cn: str):  # type: ignore[no-untyped-def]
    x509, _hashes, _serialization, _ec, _eku, NameOID = _require_cryptography()
    return x509.Name(
        [x509.NameAttribute(NameOID.COMMON_NAME, cn), x509.NameAttribute(NameOID.ORGANIZATION_NAME, "LAIF lab (test)")]
    )


def _certificate(
    subject_cn: str,
    key,
    issuer_name,
    issuer_key,
    days: int,
    *,
    ca: bool,  # type: ignore[no-untyped-def]
    server: bool = False,
    dns: Iterable[str] = (),
    ips: Iterable[str] = (),
):
    x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID = _require_cryptography()
    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(subject_cn))
        .issuer_name(issuer_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    if ca:
        builder = builder.add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
    else:
        builder = builder.add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=True,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        usages = (
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            if server
            else [ExtendedKeyUsageOID.CLIENT_AUTH]
        )
        builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        names: list[x509.GeneralName] = [x509.DNSName(name) for name in dns]
        names += [x509.IPAddress(ipaddress.ip_address(ip)) for ip in ips]
        if names:
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        builder = builder.add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()), critical=False
        )
    return builder.sign(issuer_key, hashes.SHA256())


def _pem(cert) -> bytes:  # type: ignore[no-untyped-def]
    _x509, _hashes, serialization, *_ = _require_cryptography()
    return cert.public_bytes(serialization.Encoding.PEM)


def read_passwords(path: Path) -> dict[str, str]:
    """The ``user:password`` lines of a Zenoh dictionary file."""
    passwords: dict[str, str] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if ":" in line:
                user, password = line.split(":", 1)
                passwords[user] = password
    return passwords


def _escaped(value: str) -> str:
    return json.dumps(value)[1:-1]


def render(template: str, secrets_path: str, identity: str = "", password: str = "") -> str:
    """A Zenoh config template with its placeholders filled (values JSON-escaped)."""
    return (
        template.replace(SECRETS_PLACEHOLDER, _escaped(secrets_path))
        .replace("${IDENTITY}", _escaped(identity))
        .replace("${PASSWORD}", _escaped(password))
    )


def render_credential(
    template: str, folder: Path, identity: str = "", password: str = "", dictionary_dir: str = ROUTER_CREDENTIALS_DIR
) -> str:
    """A template rendered into one self-contained file: certificates and keys of ``folder`` inlined.

    Each ``key: "${LAIF_SECRETS}/file"`` with ``key`` in :data:`INLINE_KEYS`
    becomes ``key_base64: "<base64 of folder/file>"``; the router's
    ``dictionary_file`` (Zenoh reads it only from a file) is named in
    ``dictionary_dir``. Any other reference to the secrets folder is an error:
    the credential would not work where it is installed.
    """
    text = template.replace("${IDENTITY}", _escaped(identity)).replace("${PASSWORD}", _escaped(password))

    def inline(match: re.Match[str]) -> str:
        key, colon, name = match.groups()
        if key in INLINE_KEYS:
            try:
                content = (folder / name).read_bytes()
            except OSError as exc:
                raise SettingsError(f"laif certs: {key} of the template: cannot read {folder / name}: {exc}") from None
            return f'{key}_base64{colon}"{base64.b64encode(content).decode("ascii")}"'
        if key == "dictionary_file":
            return f'{key}{colon}"{_escaped(dictionary_dir.rstrip("/") + "/" + name)}"'
        raise SettingsError(
            f"laif certs: {key} of the template refers to {SECRETS_PLACEHOLDER}/{name}, which a "
            f"self-contained credential cannot carry (only {', '.join(INLINE_KEYS)} and "
            "dictionary_file)"
        )

    text = _FILE_REFERENCE.sub(inline, text)
    # A placeholder in a comment line ("... filling ${LAIF_SECRETS}") is only words.
    text = "".join(
        line.replace(SECRETS_PLACEHOLDER, "the secrets folder") if line.lstrip().startswith("//") else line
        for line in text.splitlines(keepends=True)
    )
    if "${" in text:
        raise SettingsError(
            "laif certs: the template has a placeholder that a credential cannot fill: "
            + text[text.index("${") :].split("\n", 1)[0][:80]
        )
    return text


def generate(
    out: Path,
    router_names: Iterable[str] = ("localhost",),
    router_addresses: Iterable[str] = ("127.0.0.1",),
    identities: Iterable[str] = IDENTITIES,
    days: int = DEFAULT_DAYS,
    force: bool = False,
    templates: Path = TEMPLATES,
    secrets_path: str | None = None,
    router_credentials_dir: str = ROUTER_CREDENTIALS_DIR,
) -> dict[str, Path]:
    """Write the CA, the router's and every identity's certificate, the passwords, the Zenoh configs and credentials.

    Returns the written files by name (``ca``, ``router``, ``router_config``,
    ``passwords``, ``<identity>_config``, ``router_credential``,
    ``passwords_credential``, ``<identity>_credential``...).
    """
    identities = list(identities)
    for identity in identities:
        if not identity or not all(c.isalnum() or c in "-_." for c in identity) or identity == "router":
            raise SettingsError(f"identity {identity!r}: use letters, digits, - _ . (and not 'router')")
    for address in router_addresses:
        try:
            ipaddress.ip_address(address)
        except ValueError:
            raise SettingsError(
                f"--router-address {address!r} is not an IP address (names go to --router-name)"
            ) from None
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    (out / "zenoh").mkdir(exist_ok=True)
    written: dict[str, Path] = {}
    _require_cryptography()
    from cryptography import x509 as x509_module

    ca_key, new_ca = _new_key(out, "ca", force)
    ca_path = out / "ca.pem"
    if new_ca or not ca_path.exists():
        ca_path.write_bytes(_pem(_certificate(CA_NAME, ca_key, _name(CA_NAME), ca_key, days, ca=True)))
        new_ca = True
    issuer_name = x509_module.load_pem_x509_certificate(ca_path.read_bytes()).subject
    written["ca"] = ca_path

    def issue(name: str, cn: str, server: bool, dns: Iterable[str] = (), ips: Iterable[str] = ()) -> Path:
        key, new_key = _new_key(out, name, force)
        path = out / f"{name}.pem"
        if new_key or new_ca or force or not path.exists() or server:
            path.write_bytes(
                _pem(_certificate(cn, key, issuer_name, ca_key, days, ca=False, server=server, dns=dns, ips=ips))
            )
        return path

    written["router"] = issue("router", "router", True, list(router_names), list(router_addresses))
    passwords = {} if force else read_passwords(out / "passwords.txt")
    for identity in identities:
        written[identity] = issue(identity, identity, False, [identity])
        passwords.setdefault(identity, secrets.token_urlsafe(24))
    _write_private(out / "passwords.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()).encode())
    written["passwords"] = out / "passwords.txt"

    where = secrets_path or str(out.resolve())
    router_template = templates / "router.json5"
    client_template = templates / "client.json5"
    for template in (router_template, client_template):
        if not template.is_file():
            raise SettingsError(f"laif certs: no Zenoh config template {template} (--templates)")
    router_config = out / "zenoh" / "router.json5"
    router_config.write_text(render(router_template.read_text(), where))
    written["router_config"] = router_config
    for identity in identities:
        path = out / "zenoh" / f"{identity}.json5"
        _write_private(path, render(client_template.read_text(), where, identity, passwords[identity]).encode())
        written[f"{identity}_config"] = path

    # One file per identity (and the router's two), each holding that identity's secrets only.
    # Rendered first, written after: a template a credential cannot carry leaves none half written.
    credentials = out / "credentials"
    contents = {
        "router_credential": (
            "router.json5",
            render_credential(router_template.read_text(), out, dictionary_dir=router_credentials_dir).encode(),
        ),
        "passwords_credential": ("passwords.txt", (out / "passwords.txt").read_bytes()),
    }
    for identity in identities:
        contents[f"{identity}_credential"] = (
            f"{identity}.json5",
            render_credential(client_template.read_text(), out, identity, passwords[identity]).encode(),
        )
    credentials.mkdir(exist_ok=True)
    os.chmod(credentials, 0o700)
    for name, (file_name, content) in contents.items():
        _write_private(credentials / file_name, content)
        written[name] = credentials / file_name
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="output folder (private: keys and passwords)")
    parser.add_argument(
        "--router-name",
        action="append",
        default=None,
        metavar="DNS",
        help="DNS name of the router host in its certificate (repeatable; default localhost)",
    )
    parser.add_argument(
        "--router-address",
        action="append",
        default=None,
        metavar="IP",
        help="IP address of the router host in its certificate (repeatable; default 127.0.0.1)",
    )
    parser.add_argument(
        "--identity",
        action="append",
        default=None,
        help=f"client identity to issue (repeatable; default: {', '.join(IDENTITIES)})",
    )
    parser.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity of the certificates")
    parser.add_argument(
        "--secrets-path",
        default=None,
        help="where the folder will be on the lab machines (paths in the configs); default --out",
    )
    parser.add_argument(
        "--router-credentials-dir",
        default=ROUTER_CREDENTIALS_DIR,
        metavar="DIR",
        help="where the router finds credentials/passwords.txt when it runs (named in "
        f"credentials/router.json5); default {ROUTER_CREDENTIALS_DIR}, the credentials "
        f"folder of {ROUTER_UNIT}",
    )
    parser.add_argument("--templates", type=Path, default=TEMPLATES, help="folder of router.json5 and client.json5")
    parser.add_argument("--force", action="store_true", help="new CA, keys and passwords even if they exist")


def main(args: argparse.Namespace) -> int:
    written = generate(
        args.out,
        args.router_name or ["localhost"],
        args.router_address or ["127.0.0.1"],
        args.identity or IDENTITIES,
        args.days,
        args.force,
        args.templates,
        args.secrets_path,
        args.router_credentials_dir,
    )
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0
