"""The lab deployment across a real network boundary: two hosts made of Linux network namespaces.

The robot PC's namespace runs the router, robot bridge, fusion and viewpoint
(its ``laif launch --host robot-pc``), the GPU box's runs perception (``--host
gpu-box``); they talk only through a third namespace, the lab switch, with the
lab's TLS, passwords and access control, and have the lab machines' kernel
settings (``deploy/lab/sysctl/``). This process is the operator, on a second veth pair to the
robot PC. The scenarios run once, in order, on one lab (``laif bench faults``
runs the same ones); each test checks one of them. Then the operator's own
credential is tried from each host (``operator_origin``). The namespaces and
veths are removed at the end, also after a failure.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from laif.bench.faults.lab import AT_REST_RAD_S, MOVING_RAD_S, Lab, LabOptions
from laif.bench.faults.namespaces import _ip, lab_hosts, netns_unavailable_reason
from laif.bench.faults.report import run_scenarios
from laif.tools.sysctl import LAB_LINK_SYSCTL, read_sysctl_conf

pytest.importorskip("cryptography")
REASON = netns_unavailable_reason()
# The fixture runs the whole demo on a lab of network namespaces, once for all the tests.
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(REASON is not None, reason=f"needs Linux network namespaces: {REASON}"),
]


#: Run on a host (``python -c PROBE ARGS``): each case opens a client from a credential file, optionally with
#: another identity's certificate and key in place of its own ("" removes them), on an endpoint, and reports
#: whether it connected, how many robot states it received in 0.5 s, and whether its robot command (a
#: ``resume``: no motion) and its status query of the robot bridge were answered.
PROBE = r"""
import base64, json, sys, time
import zenoh
from laif.common import keys
from laif.common.messages import RobotCommand

args = json.loads(sys.argv[1])
cell, results = args["cell"], {}
for case in args["cases"]:
    config = zenoh.Config.from_file(case["credential"])
    other = case.get("certificate_of")
    if other is not None:
        for key, extension in (("connect_certificate_base64", "pem"), ("connect_private_key_base64", "key")):
            value = json.dumps(base64.b64encode(open(f"{args['secrets']}/{other}.{extension}", "rb").read()).decode()) \
                if other else "null"
            config.insert_json5(f"transport/link/tls/{key}", value)
    config.insert_json5("connect/endpoints", json.dumps([case["endpoint"]]))
    config.insert_json5("connect/timeout_ms", "3000")
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        results[case["name"]] = {"connected": False, "error": str(exc).splitlines()[0][:200]}
        continue
    with session:
        states = []
        subscriber = session.declare_subscriber(keys.ROBOT_STATE.key(cell), lambda sample: states.append(1))
        time.sleep(0.5)
        count = len(states)
        command = RobotCommand(stamp_ns=time.time_ns(), action="resume")
        replies = list(session.get(keys.ROBOT_COMMAND.key(cell), payload=command.encode(), timeout=1.0))
        status = list(session.get(keys.STATUS.key(cell, service="robot-bridge"), timeout=1.0))
        results[case["name"]] = {"connected": True, "states": count,
                                 "command_replies": sum(r.ok is not None for r in replies),
                                 "status_replies": sum(r.ok is not None for r in status)}
        subscriber.undeclare()
print(json.dumps(results))
"""


def operator_origin(lab: Lab) -> dict[str, Any]:
    """The operator's credential (``credentials/operator.json5``, what the lab installs) from each host."""
    h = lab.hosts
    credential = str(lab.secrets / "credentials" / "operator.json5")
    link = f"tls/{h.robot_lab_ip}:{h.tls_port}"
    cases = {
        # The GPU box holds perception's and monitor's certificates, never the operator's: with the operator's
        # password (leaked) it passes mTLS and the password check, and is nobody.
        "gpu-box": [
            {"name": "gpu_operator_password_perception_certificate", "endpoint": link, "certificate_of": "perception"},
            {"name": "gpu_operator_password_monitor_certificate", "endpoint": link, "certificate_of": "monitor"},
            {"name": "gpu_operator_password_no_certificate", "endpoint": link, "certificate_of": ""},
        ],
        "robot-pc": [
            {"name": "robot_pc_loopback_tcp", "endpoint": f"tcp/127.0.0.1:{h.router_port}"},
            {"name": "robot_pc_loopback_tls", "endpoint": f"tls/127.0.0.1:{h.tls_port}"},
            # Not on loopback: the certificate decides, not the host.
            {"name": "robot_pc_lab_address_operator_certificate", "endpoint": link},
            {"name": "robot_pc_lab_address_perception_certificate", "endpoint": link, "certificate_of": "perception"},
        ],
    }
    results: dict[str, Any] = {}
    for host, host_cases in cases.items():
        args = {
            "cell": lab.cell,
            "secrets": str(lab.secrets),
            "cases": [{**case, "credential": credential} for case in host_cases],
        }
        argv = [*h.prefix(host), sys.executable, "-c", PROBE, json.dumps(args)]
        answer = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=lab.dir, check=False)
        if answer.returncode != 0:
            raise RuntimeError(f"probe on {host} failed ({answer.returncode}): {answer.stderr[-2000:]}")
        results.update(json.loads(answer.stdout.strip().splitlines()[-1]))
    return results


@pytest.fixture(scope="module")
def report() -> Iterator[dict[str, Any]]:
    with tempfile.TemporaryDirectory(prefix="laif-lab-netns-") as folder, lab_hosts(netns=True) as hosts:
        with Lab(hosts, Path(folder), LabOptions(path_duration_s=3.0)) as lab:
            result = run_scenarios(lab)
            try:
                result["operator_origin"] = operator_origin(lab)
            except Exception as exc:  # noqa: BLE001 - reported by its test; the scenarios' tests still run
                result["operator_origin"] = {"error": f"{type(exc).__name__}: {exc}"}
            result["_logs"] = lab.log_tail(40)
        yield result
    assert netns_unavailable_reason() is None
    assert not any(name in _ip("netns", "list").stdout for name in (hosts.robot_ns, hosts.gpu_ns, hosts.switch_ns))


def scenario(report: dict[str, Any], name: str) -> dict[str, Any]:
    result = report[name]
    assert "error" not in result, f"{name}: {result['error']}\n{report['_logs']}"
    assert (result["crashes"], result["reached_robot"]) == (0, 0), result
    return result


def test_the_pipeline_runs_across_the_link(report: dict[str, Any]) -> None:
    result = scenario(report, "pipeline")
    assert result["outcome"] == "trained"
    assert result["measured_ticks"] > 0.8 * result["ticks"] > 0  # observations from the GPU box were fused
    # Same kernel clock in both namespaces: the measured offset is within its uncertainty (+ 1 ms).
    assert abs(result["clock_offset_ms"]) <= result["clock_offset_uncertainty_ms"] + 1.0


def test_cutting_the_link_stops_the_robot_within_the_watchdog_timeout_and_restoring_it_resumes(
    report: dict[str, Any],
) -> None:
    result = scenario(report, "link_cut")
    assert result["speed_before_cut_rad_s"] > MOVING_RAD_S  # it was following the viewpoint's twists
    # The viewpoint stops commanding within its observation gap, the robot is at rest within watchdog + 0.1 s.
    assert result["stop_command_latency_s"] <= result["max_observation_gap_s"] + 0.02
    assert result["stop_latency_s"] <= result["limit_s"] and result["at_rest_after_stop"]
    # The stack reports the loss: nothing has arrived from the camera for ~1 s, in the viewpoint and fusion.
    assert result["viewpoint_observation_gap_s"] > 0.9 and result["fusion_observation_age_s"] > 0.9
    assert result["viewpoint_zero_twists_for_gap"] > 0
    # Restored: observations are fused again and the robot follows twists, no service restarted.
    assert result["observations_again_s"] < 15.0 and result["robot_following_again_s"] < 15.0
    assert result["services_restarted"] == 0 and result["repetition_outcome"] == "trained"


def test_a_cut_link_is_seen_within_3_s_and_the_data_is_back_within_3_s_of_the_repair(report: dict[str, Any]) -> None:
    result = scenario(report, "link_cut")
    # Both hosts ran with the lab machines' kernel settings, which bound how long a dead TCP socket holds on.
    assert result["host_sysctls"] == read_sysctl_conf(LAB_LINK_SYSCTL)
    assert result["link_down_s"] > result["liveliness_lost_target_s"] == 3.0  # a loss after the target is seen
    assert result["liveliness_lost_after_cut_s"] is not None, "perception's liveliness never went"
    assert result["liveliness_lost_after_cut_s"] <= result["liveliness_lost_target_s"]
    assert result["data_back_after_repair_s"] is not None, "no observation after the repair"
    assert result["data_back_after_repair_s"] <= result["data_back_target_s"] == 3.0
    assert result["within_targets"]


def test_fusion_killed_in_a_repetition_leaves_the_store_intact_and_the_repetition_aborted(
    report: dict[str, Any],
) -> None:
    result = scenario(report, "fusion_kill")
    assert result["repetitions_stored_before"] >= 2
    assert result["repetitions_intact"] == result["repetitions_stored_before"]
    assert result["store_problems"] == [] and result["temp_files_left"] == [] and not result["marker_left"]
    assert "interrupted" in result["aborted_reason"]
    assert result["interrupted_repetitions"] == [result["repetition"]]
    # The store keeps serving: the next repetition reuses the number and is trained.
    assert result["next_repetition"] == result["repetition"] and result["next_outcome"] == "trained"


def test_a_restarted_router_reconnects_every_service_within_5_s(report: dict[str, Any]) -> None:
    result = scenario(report, "router_restart")
    assert result["reconnect_s"] <= 5.0


def test_twists_without_credentials_or_as_perception_do_not_move_the_robot(report: dict[str, Any]) -> None:
    result = scenario(report, "access_control")
    clients = result["clients"]
    for name in ("no_credentials", "certificate_without_password", "password_without_certificate"):
        assert not clients[name]["connected"], name
    for name in ("perception_identity", "viewpoint_identity_over_the_link"):
        assert clients[name]["connected"] and clients[name]["sent"] > 100, name
        assert clients[name]["delivered"] == 0 and clients[name]["command_replies"] == 0, name
    assert all(c["robot_max_speed_rad_s"] < MOVING_RAD_S for c in clients.values())
    # The same client code with the viewpoint's identity on the robot PC does move it: the check can see motion.
    control = result["positive_control"]
    assert control["delivered"] == control["sent"] > 100
    assert control["robot_max_speed_rad_s"] > MOVING_RAD_S
    assert result["rejected"] == result["messages_sent"] + 3


def test_a_fuzz_of_10000_hostile_messages_crashes_nothing_and_never_reaches_the_robot(report: dict[str, Any]) -> None:
    result = scenario(report, "fuzz")
    assert result["messages_sent"] >= 10_000
    assert result["handler_errors"] == 0
    assert result["robot_max_speed_rad_s"] < AT_REST_RAD_S
    assert result["replies"]["accepted"] == 0 and result["hostile_delivered"] == 0
    # Every payload that reached a service was refused by it (counted per receiving service), and every reply
    # to a hostile query was an error or a refusal (or read-only data: the model index, a status).
    assert result["rejected"] >= result["messages_sent"] - result["replies"]["data"]
    for service, counts in result["per_service"].items():
        assert counts["invalid"] > 0, service


def test_the_operators_credential_commands_the_robot_from_the_robot_pc_only(report: dict[str, Any]) -> None:
    result = report["operator_origin"]
    assert "error" not in result, f"{result.get('error')}\n{report['_logs']}"
    nobody = {"connected": True, "states": 0, "command_replies": 0, "status_replies": 0}
    # From the GPU box: the operator's password with the certificates that machine holds gets nothing at all
    # (no command, no status, not even the robot state), and without a certificate no connection.
    assert result["gpu_operator_password_perception_certificate"] == nobody
    assert result["gpu_operator_password_monitor_certificate"] == nobody
    assert result["gpu_operator_password_no_certificate"]["connected"] is False
    # On the robot PC it works: on loopback (plain TCP or TLS), or with the operator's own certificate.
    for name in ("robot_pc_loopback_tcp", "robot_pc_loopback_tls", "robot_pc_lab_address_operator_certificate"):
        got = result[name]
        assert got["connected"] and got["command_replies"] == 1 and got["status_replies"] == 1, (name, got)
        assert got["states"] > 10, (name, got)  # the 500 Hz robot state
    # Off loopback, the operator's password with another identity's certificate is nobody, on any host.
    assert result["robot_pc_lab_address_perception_certificate"] == nobody
