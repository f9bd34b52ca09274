"""``laif launch``: host maps, the router first, liveliness, restarts with a cap, a clean stop."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from laif.common import keys
from laif.common.bus import ZenohSettings, free_loopback_endpoint, open_session
from laif.common.errors import SettingsError
from laif.deployment.hostmap import load_host_map
from laif.deployment.supervisor import LaunchError, Launcher
from support.bus import alive_tokens
from support.waiting import holds_throughout, wait_for

REPO = Path(__file__).resolve().parents[1]
ECHO = REPO / "tests" / "support" / "echo_service.py"



def write_map(tmp_path: Path, endpoint: str, extra: str = "", defaults: str = "") -> Path:
    """A map with the router on ``endpoint`` and two echo services in cells a and b."""
    for cell in ("a", "b"):
        (tmp_path / f"echo_{cell}.toml").write_text(
            f'cell = "{cell}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\n')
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


def children_of(pid: int) -> list[int]:
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except (FileNotFoundError, ProcessLookupError):
                continue
            if int(fields[1]) == pid and fields[0] not in ("Z", "X"):
                children.append(int(entry.name))
    return children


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
    "unknown policy": ('[[service]]\nname = "x"\ncommand = ["true"]\nrestart = "sometimes"\n',
                       "service[0] ('x').restart = 'sometimes'"),
    "no command": ('[[service]]\nname = "x"\n', "service[0] ('x'): Value error, give exactly one of command"),
    "both command and module": ('[[service]]\nname = "x"\ncommand = ["a"]\nmodule = "m"\n', "exactly one of"),
    "typo": ('[[service]]\nname = "x"\ncomand = ["a"]\n', "service[0] ('x').comand"),
    "bad name": ('[[service]]\nname = "a/b"\ncommand = ["a"]\n', "service[0] ('a/b').name = 'a/b'"),
    "duplicate": ('[[service]]\nname = "x"\ncommand = ["a"]\n[[service]]\nname = "x"\ncommand = ["b"]\n',
                  "'x' appears more than once"),
    "negative cap": ('[defaults]\nmax_restarts = -1\n[[service]]\nname = "x"\ncommand = ["a"]\n',
                     "defaults.max_restarts = -1"),
    "router without listen": ("[router]\nhost = \"pc\"\n", "router.listen: Field required"),
    "not TOML": ("[[service]\n", "is not valid TOML"),
    "missing config": ('[[service]]\nname = "x"\ncommand = ["a"]\nconfig = "nowhere.toml"\n',
                       "service 'x': config file"),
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


def test_the_cli_reports_a_bad_map_and_a_dry_run_prints_the_plan(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[service]]\nname = "x"\ncommand = ["a"]\nrestart = "sometimes"\n')
    bad = subprocess.run([sys.executable, "-m", "laif", "launch", str(path)], capture_output=True, text=True,
                         timeout=30)
    assert bad.returncode == 1
    assert "laif launch: error: host map" in bad.stderr and "service[0] ('x').restart" in bad.stderr
    good = subprocess.run([sys.executable, "-m", "laif", "launch", str(write_map(tmp_path, "tcp/127.0.0.1:9")),
                           "--dry-run", "--host", "gpu-box"], capture_output=True, text=True, timeout=30)
    assert good.returncode == 0, good.stderr
    assert good.stdout.splitlines() == [f"echo_b (host gpu-box, restart on-failure, max 3): "
                                        f"{sys.executable} {ECHO} {tmp_path / 'echo_b.toml'}"]


# -- running ----------------------------------------------------------------------------------------


def test_router_and_two_services_run_a_killed_one_restarts_and_stop_is_clean(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    output = io.StringIO()
    with Launcher(write_map(tmp_path, endpoint), output=output) as launcher:
        launcher.wait_until_alive(timeout_s=20)
        statuses = launcher.processes
        assert {s.state for s in statuses.values()} == {"running"}
        first_pid = statuses["echo_a"].pid
        assert first_pid is not None

        # The router is the launcher's, the services are clients of it, with the map's settings.
        with open_session(ZenohSettings(connect=[endpoint])) as session:
            alive = alive_tokens(session, "laif/*/alive/*", 1.0)
            assert sorted(alive) == ["laif/a/alive/echo", "laif/b/alive/echo"]
            status = session.get(keys.STATUS.key("b", service="echo"), timeout=2.0)
            assert "elsewhere" in [r.ok.payload.to_string() for r in status if r.ok][0]

        os.kill(first_pid, signal.SIGKILL)
        assert wait_for(lambda: launcher.processes["echo_a"].pid not in (None, first_pid), 10)
        launcher.wait_until_alive(timeout_s=20)
        restarted = launcher.processes["echo_a"]
        assert restarted.state == "running" and restarted.starts == 2 and restarted.restarts == 1
        assert restarted.returncode is None
        assert launcher.processes["echo_b"].starts == 1
        pids = [s.pid for s in launcher.processes.values()]
    assert all(process_gone(pid) for pid in pids if pid is not None)  # type: ignore[arg-type]
    assert all(s.state == "stopped" and s.returncode == 0 for s in launcher.processes.values())
    assert process_gone(first_pid)
    assert "[echo_a]" in output.getvalue() and "started (pid" in output.getvalue() and "ready after" in output.getvalue()


def test_restart_cap_and_policies(tmp_path: Path) -> None:
    crash = 'import sys, time; time.sleep(0.1); print("crashing"); sys.exit(3)'
    path = tmp_path / "map.toml"
    path.write_text(f"""
[defaults]
restart_delay_s = 0.05
startup_grace_s = 0.0
[[service]]
name = "capped"
command = ["python", "-c", '{crash}']
max_restarts = 2
[[service]]
name = "never"
command = ["python", "-c", '{crash}']
restart = "no"
[[service]]
name = "always"
command = ["python", "-c", "pass"]
restart = "always"
max_restarts = 1
[[service]]
name = "done"
command = ["python", "-c", "pass"]
""")
    with Launcher(path, output=io.StringIO()) as launcher:
        assert wait_for(lambda: all(s.state in ("failed", "exited") for s in launcher.processes.values()), 15)
        starts = {name: status.starts for name, status in launcher.processes.items()}
        # No restart beyond the cap: nothing starts again for a while.
        assert holds_throughout(lambda: {n: st.starts for n, st in launcher.processes.items()} == starts, 0.3)
        statuses = launcher.processes
    capped = statuses["capped"]
    assert (capped.state, capped.starts, capped.restarts, capped.returncode) == ("failed", 3, 2, 3)
    assert capped.error is not None and "restart limit reached (2 restarts)" in capped.error
    assert (statuses["never"].state, statuses["never"].starts) == ("failed", 1)
    assert (statuses["always"].state, statuses["always"].starts) == ("exited", 2)
    assert (statuses["done"].state, statuses["done"].starts, statuses["done"].returncode) == ("exited", 1, 0)


def test_a_command_that_fails_at_once_is_an_error_naming_the_service(tmp_path: Path) -> None:
    path = tmp_path / "map.toml"
    path.write_text("""
[[service]]
name = "ok"
command = ["python", "-c", "import time; time.sleep(30)"]
[[service]]
name = "no_such_subcommand"
command = ["laif", "no-such-service"]
""")
    launcher = Launcher(path, output=io.StringIO())
    with launcher:
        with pytest.raises(LaunchError) as info:
            launcher.wait_until_alive(timeout_s=20)
        ok_pid = launcher.processes["ok"].pid
    text = str(info.value)
    assert "service 'no_such_subcommand' failed to start" in text and "exited with code 2" in text
    assert "invalid choice: 'no-such-service'" in text  # its last output
    assert launcher.failure is not None and launcher.processes["no_such_subcommand"].state == "failed"
    assert ok_pid is not None and process_gone(ok_pid)


@pytest.mark.parametrize("fail_fast", [True, False])
def test_a_program_that_does_not_exist(tmp_path: Path, fail_fast: bool) -> None:
    path = tmp_path / "map.toml"
    path.write_text(f"""
[defaults]
fail_fast = {str(fail_fast).lower()}
[[service]]
name = "ok"
command = ["python", "-c", "import time; time.sleep(30)"]
[[service]]
name = "no_such_program"
command = ["/nonexistent/program", "--flag"]
""")
    launcher = Launcher(path, output=io.StringIO())
    if fail_fast:
        with pytest.raises(LaunchError, match="service 'no_such_program' cannot be started.*/nonexistent/program"):
            launcher.start()
        assert launcher.processes["ok"].state == "stopped"
    else:
        with launcher:
            with pytest.raises(LaunchError, match="service 'no_such_program' cannot be started"):
                launcher.wait_until_alive(timeout_s=5)
            assert launcher.processes["ok"].state == "running"
    pid = launcher.processes["ok"].pid
    assert pid is not None and process_gone(pid)


STUBBORN = """
import signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print("child", child.pid, flush=True)
time.sleep(60)
"""


def test_a_service_ignoring_sigterm_is_killed_with_its_children(tmp_path: Path) -> None:
    path = tmp_path / "map.toml"
    (tmp_path / "stubborn.py").write_text(STUBBORN)
    path.write_text('[[service]]\nname = "stubborn"\ncommand = ["python", "stubborn.py"]\ncwd = "."\n'
                    "stop_timeout_s = 0.5\nstartup_grace_s = 0.0\n")
    with Launcher(path, output=io.StringIO()) as launcher:
        launcher.wait_until_alive(timeout_s=10)
        assert wait_for(lambda: any(line.startswith("child ") for line in launcher.processes["stubborn"].last_output))
        grandchild = int(launcher.processes["stubborn"].last_output[0].split()[1])
        pid = launcher.processes["stubborn"].pid
        started = time.monotonic()
    assert 0.4 < time.monotonic() - started < 3.0
    assert launcher.processes["stubborn"].returncode == -signal.SIGKILL
    assert pid is not None and process_gone(pid)
    # The group's SIGKILL reaches the orphaned grandchild asynchronously, and init reaps it after.
    assert wait_for(lambda: process_gone(grandchild), 5.0)


def test_laif_launch_stops_everything_with_exit_0_on_sigterm(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    launcher = subprocess.Popen([sys.executable, "-m", "laif", "launch", str(write_map(tmp_path, endpoint))],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    children: list[int] = []
    try:
        def services_alive() -> bool:
            try:
                with open_session(ZenohSettings(connect=[endpoint])) as session:
                    return len(alive_tokens(session, "laif/*/alive/echo")) == 2
            except SettingsError:
                return False  # the router is not up yet

        assert wait_for(services_alive, 20), "the services did not come up"
        children = children_of(launcher.pid)
        assert len(children) == 2
        launcher.send_signal(signal.SIGTERM)
        started = time.monotonic()
        code = launcher.wait(timeout=10)
        elapsed = time.monotonic() - started
        assert code == 0, launcher.stderr.read() if launcher.stderr else ""
        assert elapsed < 4.0, f"took {elapsed:.1f} s to stop"
        assert all(process_gone(pid) for pid in children)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
        for pid in children:
            if not process_gone(pid):
                os.kill(pid, signal.SIGKILL)
    assert launcher.stderr is not None
    log = launcher.stderr.read()
    assert "router listening on" in log and "[echo_b]" in log and "received SIGTERM" in log


def test_laif_launch_exits_with_an_error_when_a_service_cannot_start(tmp_path: Path) -> None:
    path = tmp_path / "map.toml"
    path.write_text('[[service]]\nname = "broken"\ncommand = ["python", "-c", "import sys; sys.exit(\'no luck\')"]\n')
    result = subprocess.run([sys.executable, "-m", "laif", "launch", str(path)], capture_output=True, text=True,
                            timeout=30)
    assert result.returncode == 1
    assert "laif launch: error: service 'broken' failed to start" in result.stderr
    assert "no luck" in result.stderr
