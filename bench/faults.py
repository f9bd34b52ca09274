"""``laif bench faults``: the two-machine lab deployment under faults and hostile input.

The lab of ``deploy/lab.toml`` runs on two hosts made of Linux network
namespaces joined by a veth pair (the "lab link"): the robot PC (router,
robot bridge, fusion, viewpoint: each host's ``laif launch``) and the GPU box
(perception), with the real security configuration (mutual TLS on the lab
link, user/password per identity, the router's access control) rendered by
``laif certs`` into a temporary folder, and the simulated robot and camera in
place of the hardware. The measuring side (the "operator") is this process,
in the initial namespace, reaching the robot PC over a second veth pair (a
management link) with the operator identity.

Scenarios, in order, each reporting its figures (``run`` returns them all):

``pipeline``        a repetition across the link: observations fused, model trained, clock offset measured
``link_cut``        the lab link down (``ip link set down``) while the robot follows twists: time until the
                    robot is at rest, what the stack reports, and the link restored: data flows again and no
                    service was restarted
``fusion_kill``     SIGKILL of fusion during a repetition, restarted by its launcher: the stored
                    repetitions intact, the running one reported aborted
``router_restart``  SIGKILL of the router process, restarted by its launcher: time until every service is
                    back (liveliness and data)
``access_control``  twists from clients without credentials, without a certificate, or with the perception
                    identity: none delivered, the robot does not move (and a positive control with the
                    viewpoint identity that does move it)
``fuzz``            >= 10000 malformed and hostile messages to every service's keys: crashes, rejected,
                    reached_robot

Every scenario's object carries ``crashes``, ``rejected`` and ``reached_robot``.
Without ``ip netns`` (not root, no iproute2) the same lab runs on loopback
("loopback" mode: everything but ``link_cut``, which is reported skipped with
the reason). The namespaces and veths are removed on every exit path.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import tomli_w
import zenoh

from laif.bench import hardening
from laif.common import keys
from laif.common.bus import Bus, QueryFailed, ZenohSettings, open_session
from laif.common.errors import LaifError
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    FingertipObservation,
    FusionEstimate,
    RepetitionCommand,
    RepetitionEvent,
    RobotCommand,
    RobotState,
    ServiceStatus,
)
from laif.deploy import DEPLOY

#: Liveliness names of the map's services (the robot bridge's token is "robot-bridge").
ALIVE_NAMES = {"router": "router", "robot_bridge": "robot-bridge", "fusion": "fusion", "viewpoint": "viewpoint",
               "perception": "perception"}
STATUS_NAMES = {"robot_bridge": "robot-bridge", "fusion": "fusion", "viewpoint": "viewpoint",
                "perception": "perception"}
#: Sections of the lab's service settings that name hardware: the test lab takes the simulator's instead.
HARDWARE_SECTIONS = {"backend", "source", "hand", "occluders", "depth", "preview", "intrinsics"}
#: Reference start configurations of repetitions 1-3 (SPEC section 6), rad.
STARTS = (
    (0.0205, -1.4097, -2.2172, -1.0383, 2.2139, -1.2630),
    (0.3533, -1.2308, -1.8594, -1.5464, 1.9796, -1.5163),
    (1.7741, -0.9472, -1.8968, -2.1336, 1.0459, 0.5071),
)
MOVING_RAD_S = 0.01      # the robot "moves" when a joint is faster than this
AT_REST_RAD_S = 1e-3     # and is "at rest" when every joint is slower than this
ROUTER_PORT, TLS_PORT = 7447, 7448


class FaultBenchError(LaifError):
    """A scenario could not run (names the step)."""


# -- network namespaces ------------------------------------------------------------------------------


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def netns_unavailable_reason() -> str | None:
    """Why the namespace scenarios cannot run here, or ``None`` when ``ip netns`` works."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    name = f"laif-probe-{os.getpid()}"
    try:
        result = _ip("netns", "add", name, check=False)
        if result.returncode != 0:
            return f"ip netns add fails: {result.stderr.strip() or result.returncode}"
        return None
    finally:
        _ip("netns", "del", name, check=False)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_namespaces() -> None:
    """Delete namespaces left by a test run whose process died (``laif-<pid>-...``)."""
    listing = _ip("netns", "list", check=False).stdout
    for line in listing.splitlines():
        match = re.match(r"^(laif-(\d+)-\w+)", line)
        if match and not _pid_alive(int(match[2])):
            _ip("netns", "del", match[1], check=False)


@dataclass
class Hosts:
    """Where each host of the lab is: namespaces and addresses (``None`` namespaces: loopback mode)."""

    robot_ns: str | None
    gpu_ns: str | None
    robot_lab_ip: str          # the robot PC on the lab link (the GPU box connects here)
    gpu_lab_ip: str
    robot_mgmt_ip: str         # the robot PC on the management link (the operator connects here)
    router_port: int = ROUTER_PORT
    tls_port: int = TLS_PORT
    lab_links: tuple[str, str] = ("", "")   # (robot side, GPU side) veth names

    @property
    def netns(self) -> bool:
        return self.robot_ns is not None

    def prefix(self, host: str) -> list[str]:
        ns = self.robot_ns if host == "robot-pc" else self.gpu_ns
        return [] if ns is None else ["ip", "netns", "exec", ns]

    def cut(self) -> None:
        """Take the lab link down (both ends)."""
        if not self.netns:
            raise FaultBenchError("cutting the link needs network namespaces")
        _ip("-n", self.robot_ns, "link", "set", self.lab_links[0], "down")  # type: ignore[arg-type]
        _ip("-n", self.gpu_ns, "link", "set", self.lab_links[1], "down")  # type: ignore[arg-type]

    def restore(self) -> None:
        _ip("-n", self.robot_ns, "link", "set", self.lab_links[0], "up")  # type: ignore[arg-type]
        _ip("-n", self.gpu_ns, "link", "set", self.lab_links[1], "up")  # type: ignore[arg-type]


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _free_subnet(pid: int) -> int:
    """A 10.231.<n>.0/29 that no interface of this namespace uses (another run's management link may)."""
    used = set(re.findall(r"inet 10\.231\.(\d+)\.", _ip("-o", "-4", "addr", "show", check=False).stdout))
    for offset in range(200):
        candidate = 16 + (pid + offset) % 200
        if str(candidate) not in used:
            return candidate
    raise FaultBenchError("no free 10.231.x.0/29 test subnet")


@contextlib.contextmanager
def lab_hosts(netns: bool) -> Iterator[Hosts]:
    """Two hosts: namespaces joined by a veth pair plus a management veth to this namespace, or loopback.

    Everything created is deleted on exit, also after an error.
    """
    if not netns:
        yield Hosts(None, None, "127.0.0.1", "127.0.0.1", "127.0.0.1", _free_port(), _free_port())
        return
    remove_stale_namespaces()
    pid = os.getpid()
    robot, gpu = f"laif-{pid}-rpc", f"laif-{pid}-gpu"
    tag = f"{pid % 100000:05d}"
    lab_r, lab_g, mgmt_r, mgmt_h = f"lr{tag}", f"lg{tag}", f"mr{tag}", f"mh{tag}"
    subnet = _free_subnet(pid)  # 10.231.<subnet>.0/29: our own test addresses
    robot_ip, gpu_ip = f"10.231.{subnet}.1", f"10.231.{subnet}.2"
    mgmt_robot_ip, mgmt_host_ip = f"10.231.{subnet}.5", f"10.231.{subnet}.6"
    try:
        for ns in (robot, gpu):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("link", "add", lab_r, "type", "veth", "peer", "name", lab_g)
        _ip("link", "set", lab_r, "netns", robot)
        _ip("link", "set", lab_g, "netns", gpu)
        _ip("-n", robot, "addr", "add", f"{robot_ip}/30", "dev", lab_r)
        _ip("-n", gpu, "addr", "add", f"{gpu_ip}/30", "dev", lab_g)
        _ip("link", "add", mgmt_h, "type", "veth", "peer", "name", mgmt_r)
        _ip("link", "set", mgmt_r, "netns", robot)
        _ip("-n", robot, "addr", "add", f"{mgmt_robot_ip}/30", "dev", mgmt_r)
        _ip("addr", "add", f"{mgmt_host_ip}/30", "dev", mgmt_h)
        for ns, link in ((robot, lab_r), (gpu, lab_g), (robot, mgmt_r)):
            _ip("-n", ns, "link", "set", link, "up")
        _ip("link", "set", mgmt_h, "up")
        yield Hosts(robot, gpu, robot_ip, gpu_ip, mgmt_robot_ip, lab_links=(lab_r, lab_g))
    finally:
        _ip("link", "del", mgmt_h, check=False)
        for ns in (robot, gpu):
            _ip("netns", "del", ns, check=False)


# -- rendering the lab's configuration for the test hosts ------------------------------------------


def service_settings(name: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The lab's settings of ``name`` with the simulator's hardware sections, plus ``overrides``."""
    file = {"robot_bridge": "robot_bridge.toml", "fusion": "fusion.toml", "viewpoint": "viewpoint.toml",
            "perception": "perception.toml"}[name]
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
    restart_delay_s: float = 0.5     # of every service (the lab: 2 s; shorter keeps the test short)


class Lab:
    """The lab deployment on :class:`Hosts`: certificates, configs, both hosts' launchers, an operator bus.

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
        self.bus: Bus | None = None
        self.states: deque[tuple[int, int, float, str]] = deque(maxlen=200_000)  # (recv ns, stamp ns, max|qdot|, mode)
        self.events: list[RepetitionEvent] = []
        self.twists: deque[CameraTwistCommand] = deque(maxlen=100_000)
        self._lock = threading.Lock()
        self._started_at = 0
        self.skill = tomllib.loads((DEPLOY / "lab" / "fusion.toml").read_text()).get("skill", "default")

    # -- configuration -----------------------------------------------------------------------------

    def render(self) -> dict[str, Path]:
        """Certificates, passwords, Zenoh configs and the host map of this lab; returns the map per host."""
        from laif.tools.certs import generate

        h = self.hosts
        generate(self.secrets, router_names=["robot-pc", "localhost"],
                 router_addresses=sorted({h.robot_lab_ip, h.robot_mgmt_ip, "127.0.0.1"}))
        local = f"tcp/127.0.0.1:{h.router_port}"
        lab_link = f"tls/{h.robot_lab_ip}:{h.tls_port}"
        zenoh_of = {
            "robot_bridge": ("robot-bridge", local), "fusion": ("fusion", local),
            "viewpoint": ("viewpoint", local), "perception": ("perception", lab_link),
        }
        configs: dict[str, Path] = {}
        for name, (identity, endpoint) in zenoh_of.items():
            overrides: dict[str, Any] = {
                "cell": self.cell,
                "zenoh": {"mode": "client", "connect": [endpoint],
                          "config_file": str(self.secrets / "zenoh" / f"{identity}.json5")},
            }
            if name == "fusion":
                # The operator (here: the scenarios) ends each repetition, also across a cut link.
                overrides.update(store_dir=str(self.store), end_at_model_duration=False, hand_lost_timeout_s=0.0)
            if name == "perception":
                overrides["source"] = {"path": {"duration_s": self.options.path_duration_s}}
            path = self.dir / f"{name}.toml"
            path.write_text(tomli_w.dumps(service_settings(name, overrides)))
            configs[name] = path
        lab = tomllib.loads((DEPLOY / "lab.toml").read_text())
        lab["cell"] = self.cell
        lab["zenoh"] = {"mode": "client", "connect": [lab_link],
                        "config_file": str(self.secrets / "zenoh" / "monitor.json5")}
        lab["defaults"]["restart_delay_s"] = self.options.restart_delay_s
        for service in lab["service"]:
            service.pop("restart_delay_s", None)
            if service["name"] == "router":
                service["command"] = ["laif", "router", "--config", str(self.secrets / "zenoh" / "router.json5"),
                                      "--listen", local, "--listen", f"tls/0.0.0.0:{h.tls_port}",
                                      "--alive", keys.ALIVE.key(self.cell, service="router")]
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
            argv = [*self.hosts.prefix(host), sys.executable, "-m", "laif", "launch", str(maps[host]),
                    "--host", host]
            self.launchers[host] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                                    stdin=subprocess.DEVNULL, cwd=self.dir)
        self.bus = self._open_operator()
        self.bus.subscribe(keys.ROBOT_STATE.key(self.cell), RobotState, self._on_state)
        self.bus.subscribe(keys.REPETITION_EVENT.key(self.cell), RepetitionEvent, self._on_event)
        self.bus.subscribe(keys.TWIST.key(self.cell), CameraTwistCommand, self.twists.append)
        self.wait_alive(set(ALIVE_NAMES.values()), timeout_s)

    def _open_operator(self) -> Bus:
        h = self.hosts
        endpoint = (f"tls/{h.robot_mgmt_ip}:{h.tls_port}" if h.netns else f"tcp/127.0.0.1:{h.router_port}")
        settings = ZenohSettings(mode="client", connect=[endpoint],
                                 config_file=self.secrets / "zenoh" / "operator.json5")
        deadline = time.monotonic() + 60.0
        while True:
            try:
                session = self._stack.enter_context(open_session(settings))
                break
            except LaifError:
                if time.monotonic() > deadline:
                    raise FaultBenchError(f"the operator cannot reach the router at {endpoint}; "
                                          f"logs in {self.dir}") from None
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
        self.bus = None
        for log in self._logs:
            log.close()
        self._logs.clear()

    # -- observation --------------------------------------------------------------------------------

    def _on_state(self, state: RobotState) -> None:
        self.states.append((time.time_ns(), state.stamp_ns, max(abs(v) for v in state.joint_velocities_rad_s),
                            state.mode))

    def _on_event(self, event: RepetitionEvent) -> None:
        with self._lock:
            self.events.append(event)

    def alive(self) -> set[str]:
        assert self.bus is not None
        try:
            replies = self.bus.session.liveliness().get(keys.ALIVE.pattern(self.cell), timeout=1.0)
            return {str(reply.ok.key_expr).rsplit("/", 1)[1] for reply in replies if reply.ok is not None}
        except zenoh.ZError:  # the router may be gone
            return set()

    def wait_alive(self, names: set[str], timeout_s: float) -> float:
        started = time.monotonic()
        while True:
            alive = self.alive()
            if names <= alive:
                return time.monotonic() - started
            if time.monotonic() - started > timeout_s:
                raise FaultBenchError(f"not alive after {timeout_s:.0f} s: {sorted(names - alive)}; "
                                      f"logs in {self.dir}: {self.log_tail()}")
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
        assert self.bus is not None
        [status] = self.bus.query(keys.STATUS.key(self.cell, service=STATUS_NAMES[service]), ServiceStatus,
                                  timeout_s=timeout_s)
        return status

    def service_pids(self) -> dict[str, int]:
        """PID of each running service (the launchers' children)."""
        markers = {"router": " router", "robot_bridge": " robot-bridge", "fusion": " fusion",
                   "viewpoint": " viewpoint", "perception": " perception"}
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

    def event(self, repetition: int, names: tuple[str, ...], timeout_s: float, after: int = 0) -> RepetitionEvent:
        """The first ``names`` event of ``repetition`` among the events from number ``after`` on."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                for e in self.events[after:]:
                    if e.repetition == repetition and e.event in names:
                        return e
            time.sleep(0.02)
        raise FaultBenchError(f"no {'/'.join(names)} event of repetition {repetition} within {timeout_s:.0f} s")

    # -- commands -----------------------------------------------------------------------------------

    def command(self, key: str, request: Any, what: str, timeout_s: float = 10.0) -> CommandReply:
        assert self.bus is not None
        try:
            [reply] = self.bus.query(key, CommandReply, request, timeout_s=timeout_s)
        except QueryFailed as exc:
            raise FaultBenchError(f"{what}: {exc}") from None
        if not reply.ok:
            raise FaultBenchError(f"{what}: refused: {reply.message}")
        return reply

    def move_to(self, joints: tuple[float, ...], timeout_s: float = 30.0) -> None:
        self.command(keys.ROBOT_COMMAND.key(self.cell),
                     RobotCommand(stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=joints), "move_to")
        time.sleep(0.1)
        self.wait_for(lambda: bool(self.states) and self.states[-1][3] != "moving"
                      and self.states[-1][2] < AT_REST_RAD_S, timeout_s, "reaching the start configuration")

    def repetition(self, action: str) -> CommandReply:
        return self.command(keys.REPETITION_COMMAND.key(self.cell),
                            RepetitionCommand(stamp_ns=time.time_ns(), action=action, skill=self.skill),  # type: ignore[arg-type]
                            f"{action} repetition")

    def start_repetition(self, start: tuple[float, ...]) -> int:
        self.move_to(start)
        with self._lock:
            self._started_at = len(self.events)
        reply = self.repetition("start")
        return int(reply.message.rsplit(" ", 1)[1])

    def finish_repetition(self, repetition: int) -> RepetitionEvent:
        self.repetition("stop")
        return self.event(repetition, ("trained", "aborted"), 60.0, after=self._started_at)


def _children(pid: int) -> list[int]:
    children: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text()
            children += [int(c) for c in text.split()]
    except OSError:
        pass
    return children


def _result(**figures: Any) -> dict[str, Any]:
    """A scenario's object: its figures plus crashes / rejected / reached_robot (0 unless given)."""
    return {"crashes": 0, "rejected": 0, "reached_robot": 0, **figures}


# -- scenarios ---------------------------------------------------------------------------------------


def scenario_pipeline(lab: Lab) -> dict[str, Any]:
    """Repetition 1 across the link: observations fused, model trained; the measured clock offset."""
    pids = lab.service_pids()
    before = lab.status("fusion").counters.get("received", 0)
    repetition = lab.start_repetition(STARTS[0])
    lab.event(repetition, ("started",), 10.0, after=lab._started_at)
    time.sleep(lab.options.path_duration_s + 0.5)
    trained = lab.finish_repetition(repetition)
    fusion = lab.status("fusion")
    perception = lab.status("perception")
    offsets = fusion.details.get("clock_offsets", {}).get("perception", {})
    return _result(
        repetition=repetition, outcome=trained.event,
        measured_ticks=trained.stats.measured_ticks if trained.stats else 0,
        ticks=trained.stats.ticks if trained.stats else 0,
        fusion_messages_received=fusion.counters.get("received", 0) - before,
        perception_frames=perception.details.get("frames"),
        clock_offset_ms=offsets.get("offset_ms"), clock_offset_uncertainty_ms=offsets.get("uncertainty_ms"),
        crashes=_crashes(pids, lab.service_pids()),
    )


def _crashes(before: dict[str, int], after: dict[str, int], expected: tuple[str, ...] = ()) -> int:
    """Services whose process is gone or was replaced (other than the ``expected`` ones)."""
    return sum(1 for name, pid in before.items() if name not in expected and after.get(name) != pid)


def scenario_link_cut(lab: Lab, max_hold_s: float = 3.5) -> dict[str, Any]:
    """Cut the lab link while the robot follows twists; restore it; nothing is restarted.

    ``stop_command_latency_s``: from the cut to the viewpoint's zero twists (its
    ``max_observation_gap_s`` after the last observation arrived);
    ``stop_latency_s``: from the cut to the robot at rest (that plus the
    deceleration at ``limits.joint_acceleration`` from the speed it had).
    """
    if not lab.hosts.netns:
        return {"skipped": "needs network namespaces (ip netns)"}
    robot = tomllib.loads((lab.dir / "robot_bridge.toml").read_text())
    viewpoint = tomllib.loads((lab.dir / "viewpoint.toml").read_text())
    watchdog_s = robot.get("loop", {}).get("command_timeout_s", 0.1)
    acceleration = robot.get("limits", {}).get("joint_acceleration", 2.0)
    pids = lab.service_pids()
    repetition = lab.start_repetition(STARTS[1])
    lab.wait_for(lambda: lab.speed_now() > MOVING_RAD_S, 15.0, "the robot following the viewpoint's twists")
    time.sleep(0.3)
    speed_before = lab.speed_now()
    cut_ns = time.time_ns()
    lab.hosts.cut()
    try:
        time.sleep(1.0)
        states = lab.states_since(cut_ns)
        moving = [s for s in states if s[2] >= AT_REST_RAD_S]
        stop_ns = moving[-1][1] if moving else cut_ns
        at_rest_after = bool(states) and all(s[2] < AT_REST_RAD_S for s in states if s[1] > stop_ns)
        twists = [t for t in list(lab.twists) if t.sender == "viewpoint" and t.stamp_ns >= cut_ns]
        nonzero = [t.stamp_ns for t in twists if any(t.linear_m_s) or any(t.angular_rad_s)]
        zero_from = min((t.stamp_ns for t in twists if not nonzero or t.stamp_ns > nonzero[-1]), default=None)
        viewpoint_status = lab.status("viewpoint")
        fusion_status = lab.status("fusion")
        lost_s = None
        while (time.time_ns() - cut_ns) / 1e9 < max_hold_s:
            if "perception" not in lab.alive():
                lost_s = (time.time_ns() - cut_ns) / 1e9
                break
            time.sleep(0.2)
    finally:
        restored_ns = time.time_ns()
        lab.hosts.restore()
    back_s = lab.wait_alive({"perception"}, 20.0)

    def observations_flow() -> bool:
        age = lab.status("fusion", timeout_s=1.0).details.get("newest_observation_age_s")
        return age is not None and age < 0.3

    lab.wait_for(observations_flow, 20.0, "observations reaching fusion again")
    resumed_s = (time.time_ns() - restored_ns) / 1e9
    lab.wait_for(lambda: lab.speed_now() > MOVING_RAD_S, 15.0, "the robot following twists again")
    moving_again_s = (time.time_ns() - restored_ns) / 1e9
    trained = lab.finish_repetition(repetition)
    after = lab.service_pids()
    return _result(
        repetition=repetition, speed_before_cut_rad_s=speed_before,
        stop_command_latency_s=None if zero_from is None else (zero_from - cut_ns) / 1e9,
        stop_latency_s=(stop_ns - cut_ns) / 1e9, at_rest_after_stop=at_rest_after,
        limit_s=watchdog_s + 0.1, watchdog_timeout_s=watchdog_s, joint_acceleration_rad_s2=acceleration,
        deceleration_bound_s=speed_before / acceleration,
        max_observation_gap_s=viewpoint.get("max_observation_gap_s"),
        viewpoint_observation_gap_s=viewpoint_status.details.get("observation_gap_s"),
        viewpoint_zero_twists_for_gap=viewpoint_status.counters.get("observation_gap", 0),
        fusion_observation_age_s=fusion_status.details.get("newest_observation_age_s"),
        perception_liveliness_lost_s=lost_s, link_down_s=(restored_ns - cut_ns) / 1e9,
        perception_back_s=back_s, observations_again_s=resumed_s, robot_following_again_s=moving_again_s,
        repetition_outcome=trained.event, services_restarted=_crashes(pids, after), crashes=_crashes(pids, after),
    )


def scenario_fusion_kill(lab: Lab) -> dict[str, Any]:
    """SIGKILL fusion in the middle of a repetition; its launcher restarts it."""
    from laif.services.fusion.store import ModelStore

    stored_before = ModelStore(lab.store).repetitions(lab.skill)
    pids = lab.service_pids()
    repetition = lab.start_repetition(STARTS[2])
    moving_s = lab.wait_for(lambda: lab.speed_now() > MOVING_RAD_S, 15.0, "the robot moving in the repetition")
    time.sleep(1.0)
    ticks = lab.status("fusion").details.get("ticks")
    os.kill(pids["fusion"], signal.SIGKILL)
    killed = time.monotonic()
    aborted = lab.event(repetition, ("aborted",), 30.0, after=lab._started_at)
    back_s = time.monotonic() - killed
    lab.wait_alive({"fusion"}, 20.0)
    status = lab.status("fusion")
    store = ModelStore(lab.store)
    intact = [rep for rep in stored_before if _loads(store, lab.skill, rep)]
    leftovers = [p.name for p in lab.store.rglob("*") if p.name.endswith(".tmp")]
    marker = (lab.store / f".running-{lab.skill}.json").exists()
    # The store serves again: the next repetition gets the interrupted one's number and is trained.
    again = lab.start_repetition(STARTS[0])
    time.sleep(1.0)
    trained = lab.finish_repetition(again)
    after = lab.service_pids()
    return _result(
        repetition=repetition, ticks_before_kill=ticks, robot_moving_after_s=moving_s,
        aborted_reason=aborted.reason, reported_after_s=back_s,
        interrupted_repetitions=status.details.get("interrupted_repetitions"),
        stored_before=stored_before, repetitions_intact=len(intact), repetitions_stored_before=len(stored_before),
        store_problems=[str(p) for p in store.problems], temp_files_left=leftovers, marker_left=marker,
        next_repetition=again, next_outcome=trained.event, next_reason=trained.reason,
        crashes=_crashes(pids, after, expected=("fusion",)),
    )


def _loads(store: Any, skill: str, repetition: int) -> bool:
    try:
        store.load(skill, repetition)
        return True
    except LaifError:
        return False


def scenario_router_restart(lab: Lab) -> dict[str, Any]:
    """SIGKILL the router process; its launcher starts a new one; every service reconnects."""
    pids = lab.service_pids()
    fusion_before = lab.status("fusion").counters.get("received", 0)
    os.kill(pids["router"], signal.SIGKILL)
    killed = time.monotonic()
    new_router = 0

    def router_back() -> bool:
        nonlocal new_router
        new_router = lab.service_pids().get("router", pids["router"])
        return new_router != pids["router"]

    lab.wait_for(router_back, 20.0, "a new router process")
    started = time.monotonic()
    names = set(ALIVE_NAMES.values())
    lab.wait_alive(names, 20.0)
    alive_s = time.monotonic() - started
    back_ns = time.time_ns()
    lab.wait_for(lambda: bool(lab.states) and lab.states[-1][0] > back_ns, 20.0, "fresh robot states")
    lab.wait_for(lambda: _received(lab, "fusion") > fusion_before, 20.0, "observations reaching fusion")
    reconnect_s = time.monotonic() - started
    after = lab.service_pids()
    return _result(router_restart_delay_s=started - killed, all_alive_s=alive_s, reconnect_s=reconnect_s,
                   limit_s=5.0, crashes=_crashes(pids, after, expected=("router",)))


def _received(lab: Lab, service: str) -> int:
    try:
        return lab.status(service, timeout_s=1.0).counters.get("received", 0)
    except QueryFailed:
        return -1


# -- hostile clients (run as subprocesses on a host) -------------------------------------------------


def _client_config(secrets: Path, identity: str | None, endpoint: str, password: bool = True,
                   certificate: bool = True) -> Any:
    if identity is None:
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("scouting/multicast/enabled", "false")
        if endpoint.startswith("tls/"):
            config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(secrets / "ca.pem")))
    else:
        config = zenoh.Config.from_file(str(secrets / "zenoh" / f"{identity}.json5"))
        if not password:
            config.insert_json5("transport/auth/usrpwd/user", "null")
            config.insert_json5("transport/auth/usrpwd/password", "null")
        if not certificate:
            config.insert_json5("transport/link/tls/connect_certificate", "null")
            config.insert_json5("transport/link/tls/connect_private_key", "null")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/timeout_ms", "1500")
    return config


def attack(secrets: Path, identity: str | None, endpoint: str, cell: str, rate_hz: float, duration_s: float,
           password: bool = True, certificate: bool = True, sender: str = "fuzz-attacker") -> dict[str, Any]:
    """Publish valid, fast camera twists as ``identity``; returns whether it connected and how many it sent."""
    try:
        session = zenoh.open(_client_config(secrets, identity, endpoint, password, certificate))
    except zenoh.ZError as exc:
        return {"connected": False, "sent": 0, "error": str(exc).splitlines()[0][:200]}
    sent = 0
    with session:
        publisher = session.declare_publisher(keys.TWIST.key(cell))
        time.sleep(0.3)
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            twist = CameraTwistCommand(stamp_ns=time.time_ns(), frame_id="base", linear_m_s=(0.0, 0.0, 0.0),
                                       angular_rad_s=(0.0, 0.0, 0.2), sender=sender)
            publisher.put(twist.encode())
            sent += 1
            time.sleep(1.0 / rate_hz)
        # A robot command too: only the operator may send one.
        command = RobotCommand(stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=STARTS[1])
        replies = list(session.get(keys.ROBOT_COMMAND.key(cell), payload=command.encode(), timeout=0.5))
    return {"connected": True, "sent": sent, "command_replies": sum(r.ok is not None for r in replies)}


def attacks(secrets: Path, clients: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`attack` for each client in turn (one process: the interpreter starts once)."""
    results = []
    for client in clients:
        started_ns = time.time_ns()
        results.append({**attack(secrets, **client), "started_ns": started_ns, "ended_ns": time.time_ns()})
    return results


def run_on(lab: Lab, host: str, command: str, args: dict[str, Any], timeout_s: float = 120.0) -> dict[str, Any]:
    """Run ``python -m laif.bench.faults <command>`` on ``host`` and return its JSON answer."""
    argv = [*lab.hosts.prefix(host), sys.executable, "-m", "laif.bench.faults", command, json.dumps(args)]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=lab.dir)
    if result.returncode != 0:
        raise FaultBenchError(f"{command} on {host} failed ({result.returncode}): {result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def scenario_access_control(lab: Lab, duration_s: float = 1.5) -> dict[str, Any]:
    """Twists from the GPU box without credentials, without a certificate, as perception; a positive control."""
    pids = lab.service_pids()
    h = lab.hosts
    link = f"tls/{h.robot_lab_ip}:{h.tls_port}"
    local = f"tcp/127.0.0.1:{h.router_port}"
    specs = {
        "no_credentials": {"identity": None, "endpoint": link},
        "certificate_without_password": {"identity": "perception", "endpoint": link, "password": False},
        "password_without_certificate": {"identity": "perception", "endpoint": link, "certificate": False},
        "perception_identity": {"identity": "perception", "endpoint": link},
        "viewpoint_identity_over_the_link": {"identity": "viewpoint", "endpoint": link},
    }
    lab.move_to(STARTS[0])  # away from the workspace limits, which would cut a twist anyway
    clients = [{**spec, "cell": lab.cell, "rate_hz": 300.0, "duration_s": duration_s,
                "sender": "fuzz-" + name.replace("_", "-")} for name, spec in specs.items()]
    answers = run_on(lab, "gpu-box", "attacks", {"secrets": str(lab.secrets), "clients": clients})
    # Positive control: the viewpoint identity on the robot PC's loopback may send twists, and moves the robot.
    control_status = lab.status("robot_bridge").details
    [control] = run_on(lab, "robot-pc", "attacks", {"secrets": str(lab.secrets), "clients": [
        {"identity": "viewpoint", "endpoint": local, "cell": lab.cell, "rate_hz": 1000.0, "duration_s": duration_s,
         "sender": "fuzz-control"}]})
    time.sleep(0.3)
    twists = list(lab.twists)
    states = list(lab.states)
    results: dict[str, Any] = {}
    sent = rejected = reached = 0
    for (name, _spec), client, answer in zip(specs.items(), clients, answers):
        delivered = sum(1 for t in twists if t.sender == client["sender"])
        moved = max((s[2] for s in states if answer["started_ns"] <= s[1] <= answer["ended_ns"] + 200_000_000),
                    default=0.0)
        results[name] = {**answer, "delivered": delivered, "robot_max_speed_rad_s": moved}
        sent += answer["sent"]
        rejected += answer["sent"] - delivered if answer["connected"] else 1
        reached += delivered + answer.get("command_replies", 0) + int(moved >= MOVING_RAD_S)
    control["delivered"] = sum(1 for t in twists if t.sender == "fuzz-control")
    control["robot_mode_before"] = control_status.get("mode")
    control["active_limits_before"] = control_status.get("active_limits")
    control["robot_max_speed_rad_s"] = max((s[2] for s in states if s[1] >= control["started_ns"]), default=0.0)
    lab.wait_for(lambda: lab.speed_now() < AT_REST_RAD_S, 10.0, "the robot at rest after the control")
    return _result(clients=results, positive_control=control, messages_sent=sent, rejected=rejected,
                   reached_robot=reached, crashes=_crashes(pids, lab.service_pids()))


# -- fuzzing -----------------------------------------------------------------------------------------


def _valid_examples(cell: str) -> dict[str, dict[str, Any]]:
    """A valid JSON document per message kind, as a base for the mutations."""
    now = time.time_ns()
    intrinsics = {"fx_px": 533.895, "fy_px": 534.07, "cx_px": 632.69, "cy_px": 379.6325, "width_px": 1280,
                  "height_px": 720}
    eye = [[1e-4, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]]
    return {
        "twist": {"schema_version": 1, "stamp_ns": now, "frame_id": "base", "linear_m_s": [0.0, 0.0, 0.0],
                  "angular_rad_s": [0.0, 0.0, 0.0], "source_stamp_ns": now, "sender": "fuzz"},
        "state": {"schema_version": 1, "stamp_ns": now, "frame_id": "base", "joint_positions_rad": list(STARTS[0]),
                  "joint_velocities_rad_s": [0.0] * 6, "camera_position_m": [0.3, 0.1, 0.5],
                  "camera_quat_wxyz": [1.0, 0.0, 0.0, 0.0], "mode": "idle", "protective_stop": False},
        "fingertip": {"schema_version": 1, "stamp_ns": now, "frame_id": "cam0_optical", "camera": "cam0", "seq": 1,
                      "hand_detected": True, "hand_score": 0.9, "pixel_uv_px": [640.0, 360.0], "depth_m": 0.5,
                      "ray_camera": [0.0, 0.0, 1.0], "point_camera_m": [0.0, 0.0, 0.5], "occluded": False,
                      "occluder_boxes": [], "intrinsics": intrinsics},
        "event": {"schema_version": 1, "stamp_ns": now, "skill": "fuzz", "repetition": 1, "event": "started",
                  "reason": "fuzz"},
        "estimate": {"schema_version": 1, "stamp_ns": now, "frame_id": "base", "skill": "fuzz", "repetition": 1,
                     "tick": 0, "t_s": 0.0, "position_m": [0.0, 0.0, 0.0], "covariance_m2": eye,
                     "prediction_m": [0.0, 0.0, 0.0], "model_covariance_m2": eye, "measurements": 1},
        "robot_command": {"schema_version": 1, "stamp_ns": now, "action": "move_to",
                          "joint_positions_rad": list(STARTS[0]), "speed_scale": 1.0},
        "repetition_command": {"schema_version": 1, "stamp_ns": now, "action": "stop", "skill": "fuzz-skill"},
    }


NUMERIC_FIELDS = {
    "twist": ["linear_m_s", "angular_rad_s"],
    "state": ["joint_positions_rad", "joint_velocities_rad_s", "camera_position_m", "camera_quat_wxyz"],
    "fingertip": ["pixel_uv_px", "point_camera_m", "ray_camera"],
    "event": [],
    "estimate": ["position_m", "prediction_m"],
    "robot_command": ["joint_positions_rad"],
    "repetition_command": [],
}


MODELS = {"twist": CameraTwistCommand, "state": RobotState, "fingertip": FingertipObservation,
          "event": RepetitionEvent, "estimate": FusionEstimate, "robot_command": RobotCommand,
          "repetition_command": RepetitionCommand}


def hostile(kind: str, example: dict[str, Any], rng: random.Random, huge: bool, lab_skill: str) -> bytes:
    """One hostile payload for a key carrying ``kind``: never a message the pipeline would act on.

    Payloads that happen to decode as a valid message are drawn again, except
    commands that are valid messages but must be refused: joint targets inside
    the joint-limit margin, repetition commands for another skill.
    """
    while True:
        payload = _hostile(kind, example, rng, huge)
        try:
            message = MODELS[kind].decode(payload)
        except LaifError:
            return payload
        if kind == "robot_command" and message.action == "move_to" and message.joint_positions_rad is not None \
                and max(abs(q) for q in message.joint_positions_rad) > 6.23:
            return payload
        if kind == "repetition_command" and message.skill != lab_skill and message.action != "start":
            return payload


def _hostile(kind: str, example: dict[str, Any], rng: random.Random, huge: bool) -> bytes:
    """One malformed payload for a key carrying ``kind`` (may by chance be valid: see :func:`hostile`)."""
    choice = rng.randrange(12 if huge else 11)
    doc = json.loads(json.dumps(example))
    numeric = NUMERIC_FIELDS[kind]
    if choice == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 512)))
    if choice == 1:
        return rng.choice([b"", b"null", b"[]", b"{}", b'"x"', b"1e999", b"{\"schema_version\":1}", b"\xff\xfe",
                           b"[" * 5000 + b"]" * 5000, b'{"a":' * 3000 + b"1" + b"}" * 3000])
    if choice == 2:  # another message's document (wrong schema)
        others = _valid_examples("x")
        return json.dumps(others[rng.choice([k for k in others if k != kind])]).encode()
    if choice == 3 and numeric:  # NaN / inf in a numeric field
        name = rng.choice(numeric)
        values = list(doc[name])
        values[rng.randrange(len(values))] = rng.choice(["NaN", "Infinity", "-Infinity", "1e999"])
        text = json.dumps(doc).replace(json.dumps(doc[name]), "[" + ", ".join(str(v) for v in values) + "]")
        return text.encode()
    if choice == 4 and numeric:  # wrong shape
        name = rng.choice(numeric)
        doc[name] = doc[name][: rng.randrange(len(doc[name]))] if rng.random() < 0.5 else doc[name] + [0.0, 1.0]
        return json.dumps(doc).encode()
    if choice == 5:  # wrong types
        name = rng.choice(list(doc))
        doc[name] = rng.choice([None, "text", {"x": 1}, [[]], -1, True])
        if name in ("frame_id", "reason", "sender", "skill", "camera") and isinstance(doc[name], str):
            doc[name] = 3.5
        return json.dumps(doc).encode()
    if choice == 6:  # unknown schema version, negative stamp, extra field
        doc[rng.choice(["schema_version", "stamp_ns", "injected"])] = rng.choice([2, -5, "x", 10**30])
        return json.dumps(doc).encode()
    if choice == 7:  # a missing field
        del doc[rng.choice([k for k in doc if k not in ("schema_version", "frame_id")] or list(doc))]
        return json.dumps(doc).encode()
    if choice == 8:  # kind-specific hostility
        return _semantic(kind, doc, rng)
    if choice == 9:  # a huge string
        doc[rng.choice(["frame_id", "sender", "reason", "skill", "camera"]) if kind != "state" else "frame_id"] = \
            "x" * rng.choice([129, 600, 20_000])
        if kind == "state":
            doc["mode"] = "x" * 300
        return json.dumps(doc).encode()
    if choice == 10:  # non-finite numbers everywhere, as numbers of another size
        return json.dumps(doc).replace("0.0", "1e400").replace("1.0", "-1e400").encode()
    if choice == 11:  # huge arrays
        name = rng.choice(numeric or ["stamp_ns"])
        doc[name] = [rng.random() for _ in range(rng.choice([1000, 50_000]))]
        return json.dumps(doc).encode()
    return json.dumps(doc).encode()[: rng.randrange(1, 200)]  # truncated JSON


def _semantic(kind: str, doc: dict[str, Any], rng: random.Random) -> bytes:
    """Valid JSON of the right fields whose values break a rule of the message."""
    if kind == "twist":
        doc["frame_id"] = rng.choice(["cam0_optical", "tool0", "world2"])   # twists are in the base frame
    elif kind == "state":
        doc["camera_quat_wxyz"] = rng.choice([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.0]])
    elif kind == "fingertip":
        choice = rng.randrange(4)
        if choice == 0:
            doc["ray_camera"] = [1.0, 1.0, 1.0]                     # not a unit vector
        elif choice == 1:
            doc["depth_m"] = rng.choice([0.0, -1.0])
        elif choice == 2:
            doc["occluder_boxes"] = [{"x_min_px": 0, "y_min_px": 0, "x_max_px": 1, "y_max_px": 1, "class_name": "a",
                                      "score": 0.5}] * 101
        else:
            doc["intrinsics"]["fx_px"] = -1.0
    elif kind == "event":
        doc["event"] = rng.choice(["exploded", "STARTED", ""])
    elif kind == "estimate":  # covariances that are not symmetric positive definite
        doc["covariance_m2"] = rng.choice([[[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                           [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                           [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                                           [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    elif kind == "robot_command":  # out-of-range joint commands
        choice = rng.randrange(4)
        if choice == 0:
            doc["joint_positions_rad"] = [rng.uniform(6.5, 100.0) * rng.choice([-1, 1]) for _ in range(6)]
        elif choice == 1:
            doc["speed_scale"] = rng.choice([0.0, -1.0, 1.5, 100.0])
        elif choice == 2:  # within [-2 pi, 2 pi] (a valid message) but inside the joint-limit margin: refused
            doc["joint_positions_rad"] = [rng.choice([-1, 1]) * rng.uniform(6.24, 6.28)] + list(STARTS[0][1:])
        else:
            doc["action"] = rng.choice(["teleport", "MOVE_TO", "reboot"])
    else:
        doc["action"] = rng.choice(["start_all", "delete", "", "START"])
    return json.dumps(doc).encode()


#: (target, kind, identity that may send it, put or query)
FUZZ_TARGETS = (
    ("twist", "twist", "viewpoint", "put"),
    ("robot_state", "state", "robot-bridge", "put"),
    ("fingertip", "fingertip", "perception", "put"),
    ("repetition_event", "event", "fusion", "put"),
    ("estimate", "estimate", "fusion", "put"),
    ("robot_command", "robot_command", "operator", "query"),
    ("repetition_command", "repetition_command", "operator", "query"),
    ("model", "repetition_command", "operator", "query"),
    ("status", "repetition_command", "operator", "query"),
)


def fuzz(secrets: Path, cell: str, local: str, tls: str, messages: int, seed: int,
         lab_skill: str = "demonstration") -> dict[str, Any]:
    """Send ``messages`` malformed messages to every key, each as the identity allowed to use it.

    Puts go as the key's publisher (so they reach the services' decoders rather
    than stop at the access control); queries as the operator. Hostile but
    valid messages from identities that may not send them (twists, robot
    states and commands as perception) are added on top, for the access control.
    Returns what was sent and the replies the queries got.
    """
    rng = random.Random(seed)
    examples = _valid_examples(cell)
    sessions: dict[str, Any] = {}
    try:
        for identity in ("viewpoint", "robot-bridge", "fusion", "operator", "perception"):
            endpoint = tls if identity == "perception" else local
            sessions[identity] = zenoh.open(_client_config(secrets, identity, endpoint))
        publishers = {}
        key_of = {"twist": keys.TWIST.key(cell), "robot_state": keys.ROBOT_STATE.key(cell),
                  "fingertip": keys.FINGERTIP.key(cell, camera="cam0"),
                  "repetition_event": keys.REPETITION_EVENT.key(cell), "estimate": keys.ESTIMATE.key(cell),
                  "robot_command": keys.ROBOT_COMMAND.key(cell), "repetition_command": keys.REPETITION_COMMAND.key(cell)}
        for target, _kind, identity, how in FUZZ_TARGETS:
            if how == "put":
                publishers[target] = sessions[identity].declare_publisher(key_of[target])
        time.sleep(0.5)
        sent = dict.fromkeys([t[0] for t in FUZZ_TARGETS], 0)
        replies = {"error": 0, "refused": 0, "accepted": 0, "data": 0, "none": 0}
        accepted_robot_commands = 0
        queries = max(1, messages // 6)
        puts = messages - queries
        put_targets = [t for t in FUZZ_TARGETS if t[3] == "put"]
        huge_budget = 40
        started = time.monotonic()
        for i in range(puts):
            target, kind, _identity, _how = put_targets[i % len(put_targets)]
            huge = huge_budget > 0 and rng.random() < 0.005
            payload = hostile(kind, examples[kind], rng, huge, lab_skill)
            huge_budget -= int(len(payload) > 100_000)
            publishers[target].put(payload)
            sent[target] += 1
            if i % 200 == 199:
                time.sleep(0.05)  # ~4000 messages/s: hostile, not a denial of service
        operator = sessions["operator"]
        timing: dict[str, float] = {}
        for i in range(queries):
            target = rng.choices(["robot_command", "repetition_command", "model", "status"], [8, 6, 5, 1])[0]
            kind = "robot_command" if target == "robot_command" else "repetition_command"
            if target == "model":
                key = rng.choice([keys.MODEL_INDEX.key(cell), f"laif/{cell}/model/x/abc", f"laif/{cell}/model/../1",
                                  f"laif/{cell}/model/fuzz/99999999999999999999", f"laif/{cell}/model/a/-1",
                                  f"laif/{cell}/model/.hidden/1", f"laif/{cell}/model/{lab_skill}/0"])
                payload = hostile(kind, examples[kind], rng, False, lab_skill) if rng.random() < 0.5 else None
            elif target == "status":
                key = keys.STATUS.key(cell, service=rng.choice(["fusion", "viewpoint", "robot-bridge", "perception"]))
                payload = hostile(kind, examples[kind], rng, False, lab_skill)
            else:
                key = key_of[target]
                payload = hostile(kind, examples[kind], rng, False, lab_skill)
            asked = time.monotonic()
            try:
                got = list(operator.get(key, payload=payload, timeout=2.0))
            except zenoh.ZError:
                got = []
            timing[target] = timing.get(target, 0.0) + time.monotonic() - asked
            sent[target] += 1
            if not got:
                replies["none"] += 1
            for reply in got:
                if reply.ok is None:
                    replies["error"] += 1
                    continue
                text = reply.ok.payload.to_bytes()
                try:
                    answer = CommandReply.decode(text)
                except LaifError:
                    replies["data"] += 1  # the model index, a status: read-only answers
                    continue
                if answer.ok:
                    replies["accepted"] += 1
                    accepted_robot_commands += int(target == "robot_command")
                else:
                    replies["refused"] += 1
        # Hostile, valid messages as an identity that may not send them.
        hostile_sent = 0
        perception = sessions["perception"]
        spoof_twist = perception.declare_publisher(keys.TWIST.key(cell))
        spoof_state = perception.declare_publisher(keys.ROBOT_STATE.key(cell))
        time.sleep(0.3)
        for _ in range(200):
            spoof_twist.put(CameraTwistCommand(stamp_ns=time.time_ns(), frame_id="base", linear_m_s=(0.0, 0.0, 0.0),
                                               angular_rad_s=(0.0, 0.0, 0.3), sender="fuzz-spoof").encode())
            state = dict(examples["state"], stamp_ns=time.time_ns(), mode="idle")
            spoof_state.put(json.dumps(state).encode())
            hostile_sent += 2
            time.sleep(0.002)
        spoof_replies = 0
        for _ in range(5):
            command = RobotCommand(stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=STARTS[1])
            spoof_replies += sum(r.ok is not None for r in perception.get(keys.ROBOT_COMMAND.key(cell),
                                                                         payload=command.encode(), timeout=0.3))
            hostile_sent += 1
        return {"sent": sent, "total": sum(sent.values()), "replies": replies, "query_seconds": timing,
                "accepted_robot_commands": accepted_robot_commands, "hostile_sent": hostile_sent,
                "hostile_command_replies": spoof_replies, "seconds": time.monotonic() - started}
    finally:
        for session in sessions.values():
            session.close()


def scenario_fuzz(lab: Lab, messages: int = 10_000, seed: int = 0) -> dict[str, Any]:
    pids = lab.service_pids()
    counters_before = {name: lab.status(name).counters for name in STATUS_NAMES}
    loop_before = lab.status("robot_bridge").details
    since = time.time_ns()
    h = lab.hosts
    answer = run_on(lab, "robot-pc", "fuzz", {"secrets": str(lab.secrets), "cell": lab.cell,
                                              "local": f"tcp/127.0.0.1:{h.router_port}",
                                              "tls": f"tls/{h.robot_lab_ip if h.netns else '127.0.0.1'}:{h.tls_port}",
                                              "messages": messages, "seed": seed, "lab_skill": lab.skill},
                    timeout_s=600.0)
    time.sleep(0.5)
    after_pids = lab.service_pids()
    alive = lab.alive()
    counters_after = {name: lab.status(name).counters for name in STATUS_NAMES}
    loop_after = lab.status("robot_bridge").details

    def delta(name: str, counter: str) -> int:
        return counters_after[name].get(counter, 0) - counters_before[name].get(counter, 0)

    per_service = {name: {"received": delta(name, "received"), "invalid": delta(name, "invalid"),
                          "queries": delta(name, "queries"), "handler_errors": delta(name, "handler_errors")}
                   for name in STATUS_NAMES}
    spoofed = sum(1 for t in list(lab.twists) if t.sender == "fuzz-spoof")
    moved = max((s[2] for s in lab.states_since(since)), default=0.0)
    invalid = sum(service["invalid"] for service in per_service.values())
    replies = answer["replies"]
    rejected = invalid + replies["error"] + replies["refused"] + (answer["hostile_sent"] - spoofed
                                                                  - answer["hostile_command_replies"])
    crashes = _crashes(pids, after_pids) + len(set(ALIVE_NAMES.values()) - alive)
    return _result(
        messages_sent=answer["total"] + answer["hostile_sent"], sent_per_key=answer["sent"], replies=replies,
        query_seconds=answer.get("query_seconds"),
        per_service=per_service, handler_errors=sum(s["handler_errors"] for s in per_service.values()),
        hostile_sent=answer["hostile_sent"], hostile_delivered=spoofed,
        robot_max_speed_rad_s=moved, seconds=answer["seconds"],
        loop_overruns=loop_after.get("overruns", 0) - loop_before.get("overruns", 0),
        crashes=crashes, rejected=rejected,
        reached_robot=spoofed + answer["accepted_robot_commands"] + answer["hostile_command_replies"]
        + int(moved >= MOVING_RAD_S),
    )


# -- the report --------------------------------------------------------------------------------------

SCENARIOS: tuple[tuple[str, Callable[[Lab], dict[str, Any]]], ...] = (
    ("pipeline", scenario_pipeline),
    ("link_cut", scenario_link_cut),
    ("fusion_kill", scenario_fusion_kill),
    ("router_restart", scenario_router_restart),
    ("access_control", scenario_access_control),
    ("fuzz", scenario_fuzz),
)


def run_scenarios(lab: Lab, only: tuple[str, ...] | None = None, fuzz_messages: int = 10_000) -> dict[str, Any]:
    """Every scenario in order on a running lab; one that fails is reported with its error, the rest still run."""
    report: dict[str, Any] = {}
    for name, scenario in SCENARIOS:
        if only is not None and name not in only:
            continue
        started = time.monotonic()
        try:
            result = scenario_fuzz(lab, fuzz_messages) if name == "fuzz" else scenario(lab)
        except Exception as exc:  # a failed scenario is a result too
            result = {"error": f"{type(exc).__name__}: {exc}", "crashes": None, "rejected": None,
                      "reached_robot": None}
            _recover(lab)
        result["scenario_s"] = round(time.monotonic() - started, 2)
        report[name] = result
    return report


def _recover(lab: Lab) -> None:
    """After a failed scenario: the link up, no repetition running, so that the next one starts clean."""
    with contextlib.suppress(Exception):
        if lab.hosts.netns:
            lab.hosts.restore()
        lab.wait_alive(set(ALIVE_NAMES.values()), 20.0)
    with contextlib.suppress(Exception):
        lab.command(keys.REPETITION_COMMAND.key(lab.cell),
                    RepetitionCommand(stamp_ns=time.time_ns(), action="abort", skill=lab.skill), "abort")
        time.sleep(0.5)


def run(quick: bool = False) -> dict[str, Any]:
    """The fault report (``laif bench faults``): the lab's scenarios (network namespaces when available, else
    loopback), then the hardening figures of :mod:`laif.bench.hardening`."""
    reason = netns_unavailable_reason()
    with tempfile.TemporaryDirectory(prefix="laif-bench-faults-") as folder, lab_hosts(reason is None) as hosts:
        with Lab(hosts, Path(folder), LabOptions(path_duration_s=3.0 if quick else 4.0)) as lab:
            report = run_scenarios(lab, fuzz_messages=10_000)
    report["mode"] = "netns" if reason is None else "loopback"
    if reason is not None:
        report["netns_unavailable"] = reason
    report |= hardening.run(quick)
    return report


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m laif.bench.faults", description="helpers run on a lab host")
    parser.add_argument("command", choices=["attacks", "fuzz"])
    parser.add_argument("args", help="JSON object of the command's arguments")
    options = parser.parse_args(argv)
    args = json.loads(options.args)
    secrets = Path(args.pop("secrets"))
    if options.command == "attacks":
        answer: Any = attacks(secrets, **args)
    else:
        answer = fuzz(secrets, **args)
    print(json.dumps(answer))
    return 0


if __name__ == "__main__":
    zenoh.init_log_from_env_or("error")
    sys.exit(_main(sys.argv[1:]))
