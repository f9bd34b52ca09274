"""Third-party checks of our Foxglove output with the official TypeScript clients (tests/node/).

`check_mcap(path)` reads an MCAP file with @mcap/core, `check_ws(url, seconds, min_per_channel)` subscribes to
a live server with @foxglove/ws-protocol; both decode every message and validate foxglove.* ones against
@foxglove/schemas and laif.* (jsonschema) ones against their channel's schema, returning the parsed JSON report.
The first call installs tests/node/node_modules from package-lock.json (`npm ci`, once, under a file lock); without
node/npm or when offline the test is skipped (set LAIF_NODE_REQUIRED=1 to fail instead). A failed check raises
NodeCheckFailed, whose `.report` is the parsed report and `.stderr` node's error output.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

NODE_DIR = Path(__file__).resolve().parents[1] / "node"
INSTALL_TIMEOUT_S = 300.0
MCAP_TIMEOUT_S = 120.0
_STAMP = NODE_DIR / "node_modules" / ".laif-installed"
_OFFLINE_MARKERS = (
    "ENOTFOUND",
    "EAI_AGAIN",
    "ECONNREFUSED",
    "ECONNRESET",
    "ETIMEDOUT",
    "ENETUNREACH",
    "network",
    "offline",
    "ERR_SOCKET_TIMEOUT",
)
_installed = False


class NodeCheckFailed(AssertionError):
    """A checker exited non-zero: `.report` is its JSON report (or None), `.stderr` what node wrote there."""

    def __init__(self, what: str, returncode: int, report: dict[str, Any] | None, stderr: str) -> None:
        self.report = report
        self.stderr = stderr
        self.returncode = returncode
        summary = json.dumps(report, indent=1)[:6000] if report is not None else "(no report)"
        super().__init__(f"{what} failed (exit {returncode}):\n{summary}\n--- stderr ---\n{stderr[-4000:]}")


def _unavailable(reason: str) -> None:
    if os.environ.get("LAIF_NODE_REQUIRED") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


def ensure_node_modules() -> Path:
    """Installs tests/node's packages once per process (and only when package-lock.json changed); returns NODE_DIR.

    Skips the calling test when node or npm is missing or npm cannot reach the registry."""
    global _installed
    if _installed:
        return NODE_DIR
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        _unavailable("node and npm are needed for the Foxglove client checks (tests/node/) and are not on PATH")
    lock_digest = hashlib.sha256((NODE_DIR / "package-lock.json").read_bytes()).hexdigest()
    with open(NODE_DIR / ".install.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # parallel test processes wait for one installation
        if not (_STAMP.exists() and _STAMP.read_text() == lock_digest):
            try:
                done = subprocess.run(
                    [npm, "ci", "--prefix", str(NODE_DIR), "--no-audit", "--no-fund"],
                    cwd=NODE_DIR,
                    capture_output=True,
                    text=True,
                    timeout=INSTALL_TIMEOUT_S,
                    check=False,
                )
            except subprocess.TimeoutExpired:
                _unavailable(f"npm ci in {NODE_DIR} took over {INSTALL_TIMEOUT_S:.0f} s (offline?)")
            if done.returncode != 0:
                output = done.stdout + done.stderr
                offline = any(marker in output for marker in _OFFLINE_MARKERS)
                output = output[-3000:]
                if offline:
                    _unavailable(f"npm ci in {NODE_DIR} could not reach the registry:\n{output}")
                raise RuntimeError(f"npm ci in {NODE_DIR} failed (exit {done.returncode}):\n{output}")
            _STAMP.write_text(lock_digest)
    _installed = True
    return NODE_DIR


def _run(what: str, args: list[str], timeout: float) -> dict[str, Any]:
    ensure_node_modules()
    done = subprocess.run(["node", *args], cwd=NODE_DIR, capture_output=True, text=True, timeout=timeout, check=False)
    try:
        report = json.loads(done.stdout)
    except json.JSONDecodeError:
        report = None
    if done.returncode != 0 or report is None:
        raise NodeCheckFailed(what, done.returncode, report, done.stderr + ("" if report else done.stdout))
    return report


def check_mcap(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Checks an MCAP file with @mcap/core; returns the report, raises NodeCheckFailed if a message fails.

    Report: {"ok", "file", "profile", "library", "errors": [...], "topics": {topic: {"schema", "schema_encoding",
    "encoding", "checked", "messages", "decoded", "failed", "error_count", "errors": [first 5]}}}."""
    path = Path(path).resolve()
    return _run(f"check_mcap {path}", [str(NODE_DIR / "check_mcap.mjs"), str(path)], MCAP_TIMEOUT_S)


def check_ws(url: str, seconds: float = 3.0, min_per_channel: int = 1) -> dict[str, Any]:
    """Subscribes to every channel of a Foxglove WebSocket server (url "ws://host:port") for `seconds`.

    Returns the report (as check_mcap's, with "subprotocol", "server" and per topic "first_receive_ms", the
    time from connecting to the topic's first message); raises NodeCheckFailed if a message fails its check,
    the connection fails, or an advertised channel got fewer than `min_per_channel` messages."""
    args = [str(NODE_DIR / "check_ws.mjs"), url, "--seconds", str(seconds), "--min-per-channel", str(min_per_channel)]
    return _run(f"check_ws {url}", args, seconds + 60.0)
