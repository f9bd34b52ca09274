"""The two hosts of the fault bench: Linux network namespaces joined by a veth pair, or loopback.

The robot PC and the GPU box are each a namespace; the lab link is a veth
pair between them and a second pair (the management link) joins the robot PC
to this process's namespace, where the operator runs. Without ``ip netns``
the hosts are this machine's loopback.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass

from laif.common.bus import free_loopback_port
from laif.common.errors import LaifError

ROUTER_PORT, TLS_PORT = 7447, 7448


class FaultBenchError(LaifError):
    """A scenario could not run (names the step)."""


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
        yield Hosts(None, None, "127.0.0.1", "127.0.0.1", "127.0.0.1", free_loopback_port(), free_loopback_port())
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
