"""The lab of ``deploy/lab.toml`` on the fault bench's :class:`~laif.bench.faults.namespaces.Hosts`.

Certificates, passwords and Zenoh configurations rendered by ``laif certs``
into a work folder, the lab's service settings with the simulated robot and
camera in place of the hardware, each host's ``laif launch``, and the
operator: this process, on the management link, with the operator identity
and the :class:`~laif.client.operator.OperatorClient`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w
import zenoh

from laif.bench.faults.namespaces import FaultBenchError, Hosts
from laif.client.operator import OperatorClient
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings, open_session
from laif.common.errors import LaifError
from laif.common.messages import (
    CameraTwistCommand,
    FingertipObservation,
    RepetitionEvent,
    RobotState,
    ServiceStatus,
)
from laif.deploy import DEPLOY

#: Liveliness names of the map's services (the robot bridge's token is "robot-bridge").
ALIVE_NAMES = {
    "router": "router",
    "robot_bridge": "robot-bridge",
    "fusion": "fusion",
    "viewpoint": "viewpoint",
    "perception": "perception",
}
STATUS_NAMES = {
    "robot_bridge": "robot-bridge",
    "fusion": "fusion",
    "viewpoint": "viewpoint",
    "perception": "perception",
}
#: Sections of the lab's service settings that name hardware: the test lab takes the simulator's instead.
HARDWARE_SECTIONS = {"backend", "source", "hand", "occluders", "depth", "preview", "intrinsics"}
MOVING_RAD_S = 0.01  # the robot "moves" when a joint is faster than this
AT_REST_RAD_S = 1e-3  # and is "at rest" when every joint is slower than this


def service_settings(name: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The lab's settings of ``name`` with the simulator's hardware sections, plus ``overrides``."""
    file = {
        "robot_bridge": "robot_bridge.toml",
        "fusion": "fusion.toml",
        "viewpoint": "viewpoint.toml",
        "perception": "perception.toml",
    }[name]
    lab = tomllib.loads((DEPLOY / "lab" / file).read_text())
    sim = tomllib.loads((DEPLOY / "sim" / file).read_text())
    merged = {key: value for key, value in lab.items() if key not in HARDWARE_SECTIONS}
    merged.update({key: value for key, value in sim.items() if key in HARDWARE_SECTIONS})
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


@dataclass
class LabOptions:
    cell: str = "lab1"
    path_duration_s: float = 4.0
    restart_delay_s: float = 0.5  # of every service (the lab: 2 s; shorter keeps the test short)


class Lab:
    """The lab deployment on :class:`Hosts`: certificates, configs, both hosts' launchers, the operator.

    Use as a context manager; leaving stops both launchers (and so every service) and closes the sessions.
    """

    def __init__(self, hosts: Hosts, workdir: Path, options: LabOptions | None = None) -> None:
        self.hosts = hosts
        self.dir = workdir
        self.options = options or LabOptions()
        self.cell = self.options.cell
        self.secrets = workdir / "secrets"
        self.store = workdir / "models"
        self.launchers: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[Any] = []
        self._stack = contextlib.ExitStack()
        self._operator: OperatorClient | None = None
        self.states: deque[tuple[int, int, float, str]] = deque(maxlen=200_000)  # (recv ns, stamp ns, max|qdot|, mode)
        self.twists: deque[CameraTwistCommand] = deque(maxlen=100_000)
        # What the operator sees of the GPU box: (recv ns, stamp ns) of its observations, and the liveliness
        # tokens appearing and vanishing, (recv ns, service, alive): a query polls, these are the events' times.
        self.observations: deque[tuple[int, int]] = deque(maxlen=100_000)
        self.tokens: deque[tuple[int, str, bool]] = deque(maxlen=10_000)
        self.skill = tomllib.loads((DEPLOY / "lab" / "fusion.toml").read_text()).get("skill", "default")

    # -- configuration -----------------------------------------------------------------------------

    def render(self) -> dict[str, Path]:
        """Certificates, passwords, Zenoh configs and the host map of this lab; returns the map per host."""
        from laif.tools.certs import generate

        h = self.hosts
        generate(
            self.secrets,
            router_names=["robot-pc", "localhost"],
            router_addresses=sorted({h.robot_lab_ip, h.robot_mgmt_ip, "127.0.0.1"}),
        )
        local = f"tcp/127.0.0.1:{h.router_port}"
        lab_link = f"tls/{h.robot_lab_ip}:{h.tls_port}"
        zenoh_of = {
            "robot_bridge": ("robot-bridge", local),
            "fusion": ("fusion", local),
            "viewpoint": ("viewpoint", local),
            "perception": ("perception", lab_link),
        }
        configs: dict[str, Path] = {}
        for name, (identity, endpoint) in zenoh_of.items():
            overrides: dict[str, Any] = {
                "cell": self.cell,
                "zenoh": {
                    "mode": "client",
                    "connect": [endpoint],
                    "config_file": str(self.secrets / "zenoh" / f"{identity}.json5"),
                },
            }
            if name == "fusion":
                # The operator (here: the scenarios) ends each repetition, also across a cut link: no end of
                # [end] may come first, however long the scenarios hold a repetition open.
                overrides.update(
                    store_dir=str(self.store),
                    end={
                        "at_model_duration": False,
                        "on_data": False,
                        "hand_lost_s": 0.0,
                        "max_duration_factor": 1000.0,
                        "max_duration_s": 3600.0,
                    },
                )
            if name == "perception":
                overrides["source"] = {"path": {"duration_s": self.options.path_duration_s}}
            path = self.dir / f"{name}.toml"
            path.write_text(tomli_w.dumps(service_settings(name, overrides)))
            configs[name] = path
        lab = tomllib.loads((DEPLOY / "lab.toml").read_text())
        lab["cell"] = self.cell
        lab["zenoh"] = {
            "mode": "client",
            "connect": [lab_link],
            "config_file": str(self.secrets / "zenoh" / "monitor.json5"),
        }
        lab["defaults"]["restart_delay_s"] = self.options.restart_delay_s
        for service in lab["service"]:
            service.pop("restart_delay_s", None)
            if service["name"] == "router":
                service["command"] = [
                    "laif",
                    "router",
                    "--config",
                    str(self.secrets / "zenoh" / "router.json5"),
                    "--listen",
                    local,
                    "--listen",
                    f"tls/0.0.0.0:{h.tls_port}",
                    "--alive",
                    keys.ALIVE.key(self.cell, service=keys.Service.ROUTER),
                ]
            else:
                service["config"] = str(configs[service["name"]])
            if "alive" in service:
                service["alive"] = keys.ALIVE.key(self.cell, service=ALIVE_NAMES[service["name"]])
        path = self.dir / "lab.toml"
        path.write_text(tomli_w.dumps(lab))
        return {"robot-pc": path, "gpu-box": path}

    # -- lifecycle ----------------------------------------------------------------------------------

    def __enter__(self) -> Lab:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def start(self, timeout_s: float = 90.0) -> None:
        maps = self.render()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        for host in ("robot-pc", "gpu-box"):
            log = open(self.dir / f"{host}.log", "wb")  # noqa: SIM115 - closed in stop()
            self._logs.append(log)
            argv = [*self.hosts.prefix(host), sys.executable, "-m", "laif", "launch", str(maps[host]), "--host", host]
            self.launchers[host] = subprocess.Popen(
                argv, stdout=log, stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL, cwd=self.dir
            )
        bus = self._open_operator()
        bus.subscribe(keys.ROBOT_STATE.key(self.cell), RobotState, self._on_state)
        bus.subscribe(keys.TWIST.key(self.cell), CameraTwistCommand, self.twists.append)
        bus.subscribe(
            keys.FINGERTIP.pattern(self.cell),
            FingertipObservation,
            lambda o: self.observations.append((time.time_ns(), o.stamp_ns)),
        )
        bus.liveliness_subscriber(keys.ALIVE.pattern(self.cell), self._on_token, history=False)
        self._operator = OperatorClient(bus, self.skill)
        self.wait_alive(set(ALIVE_NAMES.values()), timeout_s)

    def _open_operator(self) -> Bus:
        h = self.hosts
        endpoint = f"tls/{h.robot_mgmt_ip}:{h.tls_port}" if h.netns else f"tcp/127.0.0.1:{h.router_port}"
        settings = ZenohSettings(
            mode="client", connect=[endpoint], config_file=self.secrets / "zenoh" / "operator.json5"
        )
        deadline = time.monotonic() + 60.0
        while True:
            try:
                session = self._stack.enter_context(open_session(settings))
                break
            except LaifError:
                if time.monotonic() > deadline:
                    raise FaultBenchError(
                        f"the operator cannot reach the router at {endpoint}; logs in {self.dir}"
                    ) from None
                time.sleep(0.5)
        quiet = logging.getLogger("laif.bench.faults.operator")
        quiet.setLevel(logging.ERROR)  # the hostile messages it sees are expected
        return self._stack.enter_context(Bus(session, self.cell, quiet))

    def stop(self) -> None:
        for launcher in self.launchers.values():
            if launcher.poll() is None:
                launcher.send_signal(signal.SIGTERM)
        for launcher in self.launchers.values():
            try:
                launcher.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                launcher.kill()
                launcher.wait()
        self._stack.close()
        self._operator = None
        for log in self._logs:
            log.close()
        self._logs.clear()

    # -- observation --------------------------------------------------------------------------------

    def _on_state(self, state: RobotState) -> None:
        self.states.append(
            (time.time_ns(), state.stamp_ns, max(abs(v) for v in state.joint_velocities_rad_s), state.mode)
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        self.tokens.append(
            (time.time_ns(), str(sample.key_expr).rsplit("/", 1)[1], sample.kind == zenoh.SampleKind.PUT)
        )

    def alive(self) -> set[str]:
        return self.operator.alive()

    @property
    def operator(self) -> OperatorClient:
        if self._operator is None:
            raise FaultBenchError("the lab is not running: no operator client")
        return self._operator

    def wait_alive(self, names: set[str], timeout_s: float) -> float:
        started = time.monotonic()
        while True:
            alive = self.alive()
            if names <= alive:
                return time.monotonic() - started
            if time.monotonic() - started > timeout_s:
                raise FaultBenchError(
                    f"not alive after {timeout_s:.0f} s: {sorted(names - alive)}; logs in {self.dir}: {self.log_tail()}"
                )
            for host, launcher in self.launchers.items():
                if launcher.poll() is not None:
                    raise FaultBenchError(f"the {host} launcher exited ({launcher.returncode}): {self.log_tail()}")
            time.sleep(0.2)

    def log_tail(self, lines: int = 15) -> str:
        tails = []
        for host in self.launchers:
            path = self.dir / f"{host}.log"
            if path.exists():
                tails.append(f"[{host}] " + " | ".join(path.read_text(errors="replace").splitlines()[-lines:]))
        return "\n".join(tails)

    def status(self, service: str, timeout_s: float = 2.0) -> ServiceStatus:
        return self.operator.status(STATUS_NAMES[service], timeout_s)

    def service_pids(self) -> dict[str, int]:
        """PID of each running service (the launchers' children)."""
        markers = {
            "router": " router",
            "robot_bridge": " robot-bridge",
            "fusion": " fusion",
            "viewpoint": " viewpoint",
            "perception": " perception",
        }
        pids: dict[str, int] = {}
        for launcher in self.launchers.values():
            for child in _children(launcher.pid):
                try:
                    cmdline = " ".join(Path(f"/proc/{child}/cmdline").read_text().split("\0"))
                except OSError:
                    continue
                for name, marker in markers.items():
                    if f"-m laif{marker}" in cmdline:
                        pids[name] = child
        return pids

    def restarts(self) -> int:
        """How many times the launchers restarted a service (counted from their logs)."""
        total = 0
        for host in self.launchers:
            path = self.dir / f"{host}.log"
            if path.exists():
                total += path.read_text(errors="replace").count("; restarting in ")
        return total

    def states_since(self, since_ns: int) -> list[tuple[int, int, float, str]]:
        return [s for s in list(self.states) if s[1] >= since_ns]

    def speed_now(self) -> float:
        return self.states[-1][2] if self.states else 0.0

    def wait_for(self, condition: Callable[[], bool], timeout_s: float, what: str) -> float:
        started = time.monotonic()
        while not condition():
            if time.monotonic() - started > timeout_s:
                raise FaultBenchError(f"{what}: not within {timeout_s:.0f} s")
            time.sleep(0.02)
        return time.monotonic() - started

    # -- commands -----------------------------------------------------------------------------------

    def start_repetition(self, start: tuple[float, ...]) -> int:
        """Move to the ``start`` configuration, start a repetition and return its number."""
        self.operator.move_to(start, timeout_s=30.0)
        return self.operator.start_repetition().repetition

    def finish_repetition(self, repetition: int) -> RepetitionEvent:
        """Stop the repetition and wait for its model (or for its abort)."""
        self.operator.stop_repetition()
        return self.operator.wait_for_event(repetition, ("trained", "aborted"), 60.0)


def _children(pid: int) -> list[int]:
    children: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text()
            children += [int(c) for c in text.split()]
    except OSError:
        pass
    return children
