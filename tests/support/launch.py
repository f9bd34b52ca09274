"""The launcher's tests: host maps of echo services and waiting for a process to be gone."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ECHO = REPO / "tests" / "support" / "echo_service.py"


def write_map(tmp_path: Path, endpoint: str, extra: str = "", defaults: str = "") -> Path:
    """A map with the router on ``endpoint`` and two echo services in cells a and b."""
    for cell in ("a", "b"):
        (tmp_path / f"echo_{cell}.toml").write_text(
            f'cell = "{cell}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n'
        )
    path = tmp_path / "map.toml"
    path.write_text(f"""
[router]
host = "robot-pc"
listen = ["{endpoint}"]

[defaults]
restart = "on-failure"
max_restarts = 3
restart_delay_s = 0.2
startup_grace_s = 5.0
stop_timeout_s = 3.0
{defaults}

[env]
OPENBLAS_NUM_THREADS = 1

[[service]]
name = "echo_a"
host = "robot-pc"
command = ["python", "{ECHO}"]
config = "echo_a.toml"
config_flag = ""
alive = "laif/a/alive/echo"

[[service]]
name = "echo_b"
host = "gpu-box"
command = ["python", "{ECHO}"]
config = "echo_b.toml"
config_flag = ""
alive = "laif/b/alive/echo"
env = {{ LAIF_ECHO__SUFFIX = "elsewhere" }}
{extra}
""")
    return path


def process_gone(pid: int) -> bool:
    """Whether ``pid`` no longer runs (gone, or a zombie waiting for a reaper)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")
