"""The lab's host map through the launcher: the router as its own process on the robot PC (the map, not a run)."""

from __future__ import annotations

from pathlib import Path

from laif.common import keys
from laif.deployment.hostmap import load_host_map
from laif.deployment.supervisor import Launcher
from laif.tools.certs import ROUTER_CREDENTIALS_DIR

DEPLOY = Path(__file__).resolve().parents[4] / "deploy"


# -- the host map and the services' settings -----------------------------------------------------


def test_the_lab_map_runs_the_router_as_its_own_process_on_the_robot_pc() -> None:
    lab = load_host_map(DEPLOY / "lab.toml")
    assert lab.hosts() == ["gpu-box", "robot-pc"]
    assert {e.name: e.host for e in lab.service} == {
        "router": "robot-pc",
        "robot_bridge": "robot-pc",
        "fusion": "robot-pc",
        "viewpoint": "robot-pc",
        "perception": "gpu-box",
    }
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
