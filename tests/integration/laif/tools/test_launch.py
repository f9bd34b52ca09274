"""``laif launch``'s launcher against its router: two services run, a killed one restarts, the stop is clean."""

from __future__ import annotations

import io
import os
import signal
from pathlib import Path

from laif.common import keys
from laif.common.bus import ZenohSettings, free_loopback_endpoint, open_session
from laif.deployment.supervisor import Launcher
from support.bus import alive_tokens
from support.launch import process_gone, write_map
from support.waiting import wait_for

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
    assert (
        "[echo_a]" in output.getvalue() and "started (pid" in output.getvalue() and "ready after" in output.getvalue()
    )
