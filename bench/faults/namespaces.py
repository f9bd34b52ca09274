"""The two hosts of the fault bench: Linux network namespaces joined through a switch namespace, or loopback.

The robot PC and the GPU box are each a namespace, joined by the lab network:
a veth pair from each to a third namespace, the lab switch (a bridge). A
second pair (the management link) joins the robot PC to this process's
namespace, where the operator runs. Both hosts have the lab machines' kernel
settings (``deploy/lab/sysctl/``). Without ``ip netns`` the hosts are this
machine's loopback.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

from laif.common.bus import free_loopback_port
from laif.common.errors import LaifError
from laif.tools.sysctl import LAB_LINK_SYSCTL, read_sysctl_conf

ROUTER_PORT, TLS_PORT = 7447, 7448


class FaultBenchError(LaifError):
    """A scenario could not run (names the step)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def _tc(ns: str, *args: str) -> str:
    try:
        result = subprocess.run(["tc", "-n", ns, *args], capture_output=True, text=True, timeout=20, check=False)
    except FileNotFoundError:
        raise FaultBenchError("cutting the link needs the tc command (iproute2)") from None
    if result.returncode != 0:
        raise FaultBenchError(f"tc -n {ns} {' '.join(args)} failed: {result.stderr.strip() or result.returncode}")
    return result.stdout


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
    robot_lab_ip: str  # the robot PC on the lab link (the GPU box connects here)
    gpu_lab_ip: str
    robot_mgmt_ip: str  # the robot PC on the management link (the operator connects here)
    router_port: int = ROUTER_PORT
    tls_port: int = TLS_PORT
    switch_ns: str | None = None  # the lab switch's namespace
    switch_ports: tuple[str, ...] = ()  # its ports to the robot PC and to the GPU box
    sysctls: dict[str, int] = field(default_factory=dict)  # the kernel settings of both namespaces

    @property
    def netns(self) -> bool:
        return self.robot_ns is not None

    def prefix(self, host: str) -> list[str]:
        ns = self.robot_ns if host == "robot-pc" else self.gpu_ns
        return [] if ns is None else ["ip", "netns", "exec", ns]

    def cut(self) -> None:
        """The lab switch stops forwarding: both hosts keep their link up and lose every frame between them.

        Taking a host's own link down instead would be a milder fault: its
        kernel then fails each send at once (no route), which ends a socket
        sooner than the silent loss of a cable cut behind a switch.
        """
        if self.switch_ns is None:
            raise FaultBenchError("cutting the link needs network namespaces")
        for port in self.switch_ports:  # a queue of length 0 drops every frame it is given
            _tc(self.switch_ns, "qdisc", "replace", "dev", port, "root", "pfifo", "limit", "0")

    def restore(self) -> None:
        """The switch forwards again (also when the link was not cut: a failed scenario's cleanup calls it)."""
        if self.switch_ns is None:
            raise FaultBenchError("restoring the link needs network namespaces")
        for port in self.switch_ports:
            if "pfifo" in _tc(self.switch_ns, "qdisc", "show", "dev", port, "root"):
                _tc(self.switch_ns, "qdisc", "del", "dev", port, "root")


def _free_subnet(pid: int) -> int:
    """A 10.231.<n>.0/29 that no interface of this namespace uses (another run's management link may)."""
    used = set(re.findall(r"inet 10\.231\.(\d+)\.", _ip("-o", "-4", "addr", "show", check=False).stdout))
    for offset in range(200):
        candidate = 16 + (pid + offset) % 200
        if str(candidate) not in used:
            return candidate
    raise FaultBenchError("no free 10.231.x.0/29 test subnet")


def _sysctl(ns: str, name: str, value: int) -> None:
    # The net.* settings belong to the namespace of the process that writes them.
    result = subprocess.run(
        ["ip", "netns", "exec", ns, "sysctl", "-q", "-w", f"{name}={value}"],
        capture_output=True,
        text=True,
        timeout=20,
        check=False,
    )
    if result.returncode != 0:
        raise FaultBenchError(
            f"cannot set {name} = {value} in namespace {ns}: {result.stderr.strip() or result.returncode}"
        )


@contextlib.contextmanager
def lab_hosts(netns: bool, sysctls: Mapping[str, int] | None = None) -> Iterator[Hosts]:
    """Two hosts: namespaces joined through a switch namespace plus a management veth to this one, or loopback.

    ``sysctls`` are the kernel settings of both namespaces: by default the
    lab machines' (:data:`~laif.tools.sysctl.LAB_LINK_SYSCTL`); ``{}`` keeps
    the kernel's defaults. Loopback mode changes none of this machine's.
    Everything created is deleted on exit, also after an error.
    """
    if not netns:
        yield Hosts(None, None, "127.0.0.1", "127.0.0.1", "127.0.0.1", free_loopback_port(), free_loopback_port())
        return
    settings = dict(read_sysctl_conf(LAB_LINK_SYSCTL) if sysctls is None else sysctls)
    remove_stale_namespaces()
    pid = os.getpid()
    robot, gpu, switch = f"laif-{pid}-rpc", f"laif-{pid}-gpu", f"laif-{pid}-lan"
    tag = f"{pid % 100000:05d}"
    lab_r, lab_g, port_r, port_g, mgmt_r, mgmt_h = (f"{kind}{tag}" for kind in ("lr", "lg", "sr", "sg", "mr", "mh"))
    subnet = _free_subnet(pid)  # 10.231.<subnet>.0/29: our own test addresses
    robot_ip, gpu_ip = f"10.231.{subnet}.1", f"10.231.{subnet}.2"
    mgmt_robot_ip, mgmt_host_ip = f"10.231.{subnet}.5", f"10.231.{subnet}.6"
    try:
        for ns in (robot, gpu, switch):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        for ns in (robot, gpu):
            for name, value in settings.items():
                _sysctl(ns, name, value)
        _ip("-n", switch, "link", "add", "lan", "type", "bridge")
        for host, link, port, address in ((robot, lab_r, port_r, robot_ip), (gpu, lab_g, port_g, gpu_ip)):
            _ip("link", "add", link, "type", "veth", "peer", "name", port)
            _ip("link", "set", link, "netns", host)
            _ip("link", "set", port, "netns", switch)
            _ip("-n", switch, "link", "set", port, "master", "lan")
            _ip("-n", host, "addr", "add", f"{address}/30", "dev", link)
            _ip("-n", switch, "link", "set", port, "up")
            _ip("-n", host, "link", "set", link, "up")
        _ip("-n", switch, "link", "set", "lan", "up")
        _ip("link", "add", mgmt_h, "type", "veth", "peer", "name", mgmt_r)
        _ip("link", "set", mgmt_r, "netns", robot)
        _ip("-n", robot, "addr", "add", f"{mgmt_robot_ip}/30", "dev", mgmt_r)
        _ip("addr", "add", f"{mgmt_host_ip}/30", "dev", mgmt_h)
        _ip("-n", robot, "link", "set", mgmt_r, "up")
        _ip("link", "set", mgmt_h, "up")
        yield Hosts(
            robot,
            gpu,
            robot_ip,
            gpu_ip,
            mgmt_robot_ip,
            switch_ns=switch,
            switch_ports=(port_r, port_g),
            sysctls=settings,
        )
    finally:
        _ip("link", "del", mgmt_h, check=False)
        for ns in (robot, gpu, switch):
            _ip("netns", "del", ns, check=False)
