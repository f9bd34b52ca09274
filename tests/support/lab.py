"""The lab's secrets as ``laif certs`` writes them, once for the whole run, as a pytest fixture.

``tests/conftest.py`` registers this module as a plugin (the certificate and ACL tests share the fixture).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from laif.tools.certs import generate


@pytest.fixture(scope="session")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of ``laif certs`` output for a router named robot-pc at 127.0.0.1 and 192.168.1.2."""
    out = tmp_path_factory.mktemp("lab") / "secrets"
    # The router's credential names its dictionary in the folder it is read from (here: credentials/ itself).
    generate(
        out,
        router_names=["robot-pc", "localhost"],
        router_addresses=["127.0.0.1", "192.168.1.2"],
        router_credentials_dir=str(out / "credentials"),
    )
    return out
