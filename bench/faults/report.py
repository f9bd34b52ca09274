"""``laif bench faults``: the scenarios in order on one lab, then the hardening figures."""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from laif.bench import hardening
from laif.bench.faults.lab import ALIVE_NAMES, Lab, LabOptions
from laif.bench.faults.namespaces import lab_hosts, netns_unavailable_reason
from laif.bench.faults.scenarios import (
    scenario_access_control,
    scenario_fusion_kill,
    scenario_fuzz,
    scenario_link_cut,
    scenario_pipeline,
    scenario_router_restart,
)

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
        except Exception as exc:  # noqa: BLE001 - a failed scenario is a result too
            result = {"error": f"{type(exc).__name__}: {exc}", "crashes": None, "rejected": None, "reached_robot": None}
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
        lab.operator.abort_repetition()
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
