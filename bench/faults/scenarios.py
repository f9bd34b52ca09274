"""The fault scenarios, each run on a running :class:`~laif.bench.faults.lab.Lab` and returning its figures.

Every scenario's object carries ``crashes``, ``rejected`` and ``reached_robot``
(see :mod:`laif.bench.faults`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from typing import Any

from laif.bench.faults.lab import ALIVE_NAMES, AT_REST_RAD_S, MOVING_RAD_S, STATUS_NAMES, Lab
from laif.bench.faults.namespaces import FaultBenchError
from laif.client.operator import OperatorError
from laif.common import keys
from laif.common.errors import LaifError
from laif.common.reference import REFERENCE_STARTS

#: A cut lab link is seen (perception's liveliness token gone) within this long, s,
LIVELINESS_LOST_TARGET_S = 3.0
#: and after the repair the first new observation arrives within this long, s (issue 24).
DATA_BACK_TARGET_S = 3.0


def _result(**figures: Any) -> dict[str, Any]:
    """A scenario's object: its figures plus crashes / rejected / reached_robot (0 unless given)."""
    return {"crashes": 0, "rejected": 0, "reached_robot": 0, **figures}


def scenario_pipeline(lab: Lab) -> dict[str, Any]:
    """Repetition 1 across the link: observations fused, model trained; the measured clock offset."""
    pids = lab.service_pids()
    before = lab.status(keys.Service.FUSION).counters.get("received", 0)
    repetition = lab.start_repetition(REFERENCE_STARTS[0])
    lab.operator.wait_for_event(repetition, "started", 10.0)
    time.sleep(lab.options.path_duration_s + 0.5)
    trained = lab.finish_repetition(repetition)
    fusion = lab.status(keys.Service.FUSION)
    perception = lab.status(keys.Service.PERCEPTION)
    offsets = fusion.details.get("clock_offsets", {}).get("perception", {})
    return _result(
        repetition=repetition,
        outcome=trained.event,
        measured_ticks=trained.stats.measured_ticks if trained.stats else 0,
        ticks=trained.stats.ticks if trained.stats else 0,
        fusion_messages_received=fusion.counters.get("received", 0) - before,
        perception_frames=perception.details.get("frames"),
        clock_offset_ms=offsets.get("offset_ms"),
        clock_offset_uncertainty_ms=offsets.get("uncertainty_ms"),
        crashes=_crashes(pids, lab.service_pids()),
    )


def _crashes(before: dict[str, int], after: dict[str, int], expected: tuple[str, ...] = ()) -> int:
    """Services whose process is gone or was replaced (other than the ``expected`` ones)."""
    return sum(1 for name, pid in before.items() if name not in expected and after.get(name) != pid)


def scenario_link_cut(
    lab: Lab,
    hold_s: float = 3.5,
    liveliness_target_s: float = LIVELINESS_LOST_TARGET_S,
    data_back_target_s: float = DATA_BACK_TARGET_S,
) -> dict[str, Any]:
    """Cut the lab link for ``hold_s`` while the robot follows twists; restore it; nothing is restarted.

    The cut is :meth:`~laif.bench.faults.namespaces.Hosts.cut`: the lab switch drops every frame.

    ``stop_command_latency_s``: from the cut to the viewpoint's zero twists (its
    ``max_observation_gap_s`` after the last observation arrived);
    ``stop_latency_s``: from the cut to the robot at rest (that plus the
    deceleration at ``limits.joint_acceleration_rad_s2`` from the speed it had).
    ``liveliness_lost_after_cut_s``: from the cut to the operator's liveliness
    subscriber seeing perception's token go (also when that happens only after
    the repair; ``None``: never); ``data_back_after_repair_s``: from the repair
    to the first observation captured after it reaching the operator. Their
    targets are ``liveliness_lost_target_s`` and ``data_back_target_s``;
    ``host_sysctls`` the kernel settings both hosts ran with. The link stays
    cut ``hold_s`` (longer than the liveliness target and the lease) whatever
    happens, so every run repairs a link whose sessions are gone.
    """
    if not lab.hosts.netns:
        return {"skipped": "needs network namespaces (ip netns)"}
    robot = tomllib.loads((lab.dir / "robot_bridge.toml").read_text())
    viewpoint = tomllib.loads((lab.dir / "viewpoint.toml").read_text())
    watchdog_s = robot.get("loop", {}).get("command_timeout_s", 0.1)
    acceleration = robot.get("limits", {}).get("joint_acceleration_rad_s2", 2.0)
    pids = lab.service_pids()
    repetition = lab.start_repetition(REFERENCE_STARTS[1])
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
        viewpoint_status = lab.status(keys.Service.VIEWPOINT)
        fusion_status = lab.status(keys.Service.FUSION)
        lost_s = None
        while (time.time_ns() - cut_ns) / 1e9 < hold_s:
            if lost_s is None and "perception" not in lab.alive():
                lost_s = (time.time_ns() - cut_ns) / 1e9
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
    gone_ns = min(
        (ns for ns, service, alive in list(lab.tokens) if service == "perception" and not alive and ns >= cut_ns),
        default=None,
    )
    fresh_ns = min((ns for ns, stamp_ns in list(lab.observations) if stamp_ns >= restored_ns), default=None)
    liveliness_lost_s = None if gone_ns is None else (gone_ns - cut_ns) / 1e9
    data_back_s = None if fresh_ns is None else (fresh_ns - restored_ns) / 1e9
    return _result(
        repetition=repetition,
        speed_before_cut_rad_s=speed_before,
        stop_command_latency_s=None if zero_from is None else (zero_from - cut_ns) / 1e9,
        stop_latency_s=(stop_ns - cut_ns) / 1e9,
        at_rest_after_stop=at_rest_after,
        limit_s=watchdog_s + 0.1,
        watchdog_timeout_s=watchdog_s,
        joint_acceleration_rad_s2=acceleration,
        deceleration_bound_s=speed_before / acceleration,
        max_observation_gap_s=viewpoint.get("max_observation_gap_s"),
        viewpoint_observation_gap_s=viewpoint_status.details.get("observation_gap_s"),
        viewpoint_zero_twists_for_gap=viewpoint_status.counters.get("observation_gap", 0),
        fusion_observation_age_s=fusion_status.details.get("newest_observation_age_s"),
        perception_liveliness_lost_s=lost_s,
        link_down_s=(restored_ns - cut_ns) / 1e9,
        perception_back_s=back_s,
        observations_again_s=resumed_s,
        robot_following_again_s=moving_again_s,
        liveliness_lost_after_cut_s=liveliness_lost_s,
        liveliness_lost_target_s=liveliness_target_s,
        data_back_after_repair_s=data_back_s,
        data_back_target_s=data_back_target_s,
        host_sysctls=lab.hosts.sysctls,
        within_targets=(
            liveliness_lost_s is not None
            and liveliness_lost_s <= liveliness_target_s
            and data_back_s is not None
            and data_back_s <= data_back_target_s
        ),
        repetition_outcome=trained.event,
        services_restarted=_crashes(pids, after),
        crashes=_crashes(pids, after),
    )


def scenario_fusion_kill(lab: Lab) -> dict[str, Any]:
    """SIGKILL fusion in the middle of a repetition; its launcher restarts it."""
    from laif.services.fusion.store import ModelStore

    stored_before = ModelStore(lab.store).repetitions(lab.skill)
    pids = lab.service_pids()
    repetition = lab.start_repetition(REFERENCE_STARTS[2])
    moving_s = lab.wait_for(lambda: lab.speed_now() > MOVING_RAD_S, 15.0, "the robot moving in the repetition")
    time.sleep(1.0)
    ticks = lab.status(keys.Service.FUSION).details.get("ticks")
    os.kill(pids["fusion"], signal.SIGKILL)
    killed = time.monotonic()
    aborted = lab.operator.wait_for_event(repetition, "aborted", 30.0)
    back_s = time.monotonic() - killed
    lab.wait_alive({"fusion"}, 20.0)
    status = lab.status(keys.Service.FUSION)
    store = ModelStore(lab.store)
    intact = [rep for rep in stored_before if _loads(store, lab.skill, rep)]
    leftovers = [p.name for p in lab.store.rglob("*") if p.name.endswith(".tmp")]
    marker = (lab.store / f".running-{lab.skill}.json").exists()
    # The store serves again: the next repetition gets the interrupted one's number and is trained.
    again = lab.start_repetition(REFERENCE_STARTS[0])
    time.sleep(1.0)
    trained = lab.finish_repetition(again)
    after = lab.service_pids()
    return _result(
        repetition=repetition,
        ticks_before_kill=ticks,
        robot_moving_after_s=moving_s,
        aborted_reason=aborted.reason,
        reported_after_s=back_s,
        interrupted_repetitions=status.details.get("interrupted_repetitions"),
        stored_before=stored_before,
        repetitions_intact=len(intact),
        repetitions_stored_before=len(stored_before),
        store_problems=[str(p) for p in store.problems],
        temp_files_left=leftovers,
        marker_left=marker,
        next_repetition=again,
        next_outcome=trained.event,
        next_reason=trained.reason,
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
    fusion_before = lab.status(keys.Service.FUSION).counters.get("received", 0)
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
    return _result(
        router_restart_delay_s=started - killed,
        all_alive_s=alive_s,
        reconnect_s=reconnect_s,
        limit_s=5.0,
        crashes=_crashes(pids, after, expected=("router",)),
    )


def _received(lab: Lab, service: str) -> int:
    try:
        return lab.status(service, timeout_s=1.0).counters.get("received", 0)
    except OperatorError:
        return -1


def run_on(lab: Lab, host: str, command: str, args: dict[str, Any], timeout_s: float = 120.0) -> dict[str, Any]:
    """Run ``python -m laif.bench.faults <command>`` on ``host`` and return its JSON answer."""
    argv = [*lab.hosts.prefix(host), sys.executable, "-m", "laif.bench.faults", command, json.dumps(args)]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=lab.dir, check=False)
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
    # Away from the workspace limits, which would cut a twist anyway.
    lab.operator.move_to(REFERENCE_STARTS[0], timeout_s=30.0)
    clients = [
        {
            **spec,
            "cell": lab.cell,
            "rate_hz": 300.0,
            "duration_s": duration_s,
            "sender": "fuzz-" + name.replace("_", "-"),
        }
        for name, spec in specs.items()
    ]
    answers = run_on(lab, "gpu-box", "attacks", {"secrets": str(lab.secrets), "clients": clients})
    # Positive control: the viewpoint identity on the robot PC's loopback may send twists, and moves the robot.
    control_status = lab.status("robot_bridge").details
    [control] = run_on(
        lab,
        "robot-pc",
        "attacks",
        {
            "secrets": str(lab.secrets),
            "clients": [
                {
                    "identity": "viewpoint",
                    "endpoint": local,
                    "cell": lab.cell,
                    "rate_hz": 1000.0,
                    "duration_s": duration_s,
                    "sender": "fuzz-control",
                }
            ],
        },
    )
    time.sleep(0.3)
    twists = list(lab.twists)
    states = list(lab.states)
    results: dict[str, Any] = {}
    sent = rejected = reached = 0
    for (name, _spec), client, answer in zip(specs.items(), clients, answers, strict=True):
        delivered = sum(1 for t in twists if t.sender == client["sender"])
        moved = max(
            (s[2] for s in states if answer["started_ns"] <= s[1] <= answer["ended_ns"] + 200_000_000), default=0.0
        )
        results[name] = {**answer, "delivered": delivered, "robot_max_speed_rad_s": moved}
        sent += answer["sent"]
        rejected += answer["sent"] - delivered if answer["connected"] else 1
        reached += delivered + answer.get("command_replies", 0) + int(moved >= MOVING_RAD_S)
    control["delivered"] = sum(1 for t in twists if t.sender == "fuzz-control")
    control["robot_mode_before"] = control_status.get("mode")
    control["active_limits_before"] = control_status.get("active_limits")
    control["robot_max_speed_rad_s"] = max((s[2] for s in states if s[1] >= control["started_ns"]), default=0.0)
    lab.wait_for(lambda: lab.speed_now() < AT_REST_RAD_S, 10.0, "the robot at rest after the control")
    return _result(
        clients=results,
        positive_control=control,
        messages_sent=sent,
        rejected=rejected,
        reached_robot=reached,
        crashes=_crashes(pids, lab.service_pids()),
    )


def scenario_fuzz(lab: Lab, messages: int = 10_000, seed: int = 0) -> dict[str, Any]:
    pids = lab.service_pids()
    counters_before = {name: lab.status(name).counters for name in STATUS_NAMES}
    loop_before = lab.status("robot_bridge").details
    since = time.time_ns()
    h = lab.hosts
    answer = run_on(
        lab,
        "robot-pc",
        "fuzz",
        {
            "secrets": str(lab.secrets),
            "cell": lab.cell,
            "local": f"tcp/127.0.0.1:{h.router_port}",
            "tls": f"tls/{h.robot_lab_ip if h.netns else '127.0.0.1'}:{h.tls_port}",
            "messages": messages,
            "seed": seed,
            "lab_skill": lab.skill,
        },
        timeout_s=600.0,
    )
    time.sleep(0.5)
    after_pids = lab.service_pids()
    alive = lab.alive()
    counters_after = {name: lab.status(name).counters for name in STATUS_NAMES}
    loop_after = lab.status("robot_bridge").details

    def delta(name: str, counter: str) -> int:
        return counters_after[name].get(counter, 0) - counters_before[name].get(counter, 0)

    per_service = {
        name: {
            "received": delta(name, "received"),
            "invalid": delta(name, "invalid"),
            "queries": delta(name, "queries"),
            "handler_errors": delta(name, "handler_errors"),
        }
        for name in STATUS_NAMES
    }
    spoofed = sum(1 for t in list(lab.twists) if t.sender == "fuzz-spoof")
    moved = max((s[2] for s in lab.states_since(since)), default=0.0)
    invalid = sum(service["invalid"] for service in per_service.values())
    replies = answer["replies"]
    rejected = (
        invalid
        + replies["error"]
        + replies["refused"]
        + (answer["hostile_sent"] - spoofed - answer["hostile_command_replies"])
    )
    crashes = _crashes(pids, after_pids) + len(set(ALIVE_NAMES.values()) - alive)
    return _result(
        messages_sent=answer["total"] + answer["hostile_sent"],
        sent_per_key=answer["sent"],
        replies=replies,
        query_seconds=answer.get("query_seconds"),
        per_service=per_service,
        handler_errors=sum(s["handler_errors"] for s in per_service.values()),
        hostile_sent=answer["hostile_sent"],
        hostile_delivered=spoofed,
        robot_max_speed_rad_s=moved,
        seconds=answer["seconds"],
        loop_overruns=loop_after.get("overruns", 0) - loop_before.get("overruns", 0),
        crashes=crashes,
        rejected=rejected,
        reached_robot=spoofed
        + answer["accepted_robot_commands"]
        + answer["hostile_command_replies"]
        + int(moved >= MOVING_RAD_S),
    )
