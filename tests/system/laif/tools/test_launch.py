"""``laif launch`` with processes: the command line, restarts with a cap and the policies, a program that fails or
is missing, SIGTERM to everything, a service ignoring SIGTERM killed with its children."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from laif.common.bus import ZenohSettings, free_loopback_endpoint, open_session
from laif.common.errors import SettingsError
from laif.deployment.supervisor import Launcher, LaunchError
from support.bus import alive_tokens
from support.launch import ECHO, process_gone, write_map
from support.waiting import holds_throughout, wait_for

STUBBORN = """
import signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print("child", child.pid, flush=True)
time.sleep(60)
"""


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


def test_the_cli_reports_a_bad_map_and_a_dry_run_prints_the_plan(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[service]]\nname = "x"\ncommand = ["a"]\nrestart = "sometimes"\n')
    bad = subprocess.run(
        [sys.executable, "-m", "laif", "launch", str(path)], capture_output=True, text=True, timeout=30, check=False
    )
    assert bad.returncode == 1
    assert "laif launch: error: host map" in bad.stderr and "service[0] ('x').restart" in bad.stderr
    good = subprocess.run(
        [
            sys.executable,
            "-m",
            "laif",
            "launch",
            str(write_map(tmp_path, "tcp/127.0.0.1:9")),
            "--dry-run",
            "--host",
            "gpu-box",
        ],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert good.returncode == 0, good.stderr
    assert good.stdout.splitlines() == [
        f"echo_b (host gpu-box, restart on-failure, max 3): {sys.executable} {ECHO} {tmp_path / 'echo_b.toml'}"
    ]


def test_laif_launch_stops_everything_with_exit_0_on_sigterm(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "laif", "launch", str(write_map(tmp_path, endpoint))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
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
    result = subprocess.run(
        [sys.executable, "-m", "laif", "launch", str(path)], capture_output=True, text=True, timeout=30, check=False
    )
    assert result.returncode == 1
    assert "laif launch: error: service 'broken' failed to start" in result.stderr
    assert "no luck" in result.stderr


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


def test_a_service_ignoring_sigterm_is_killed_with_its_children(tmp_path: Path) -> None:
    path = tmp_path / "map.toml"
    (tmp_path / "stubborn.py").write_text(STUBBORN)
    path.write_text(
        '[[service]]\nname = "stubborn"\ncommand = ["python", "stubborn.py"]\ncwd = "."\n'
        "stop_timeout_s = 0.5\nstartup_grace_s = 0.0\n"
    )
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
