"""The operator client against the real robot bridge (simulated UR5e) and fusion service over a Zenoh router."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from laif.client.operator import FUSION, ROBOT_BRIDGE, OperatorClient, OperatorError
from laif.common import keys
from laif.common.bus import Bus, ZenohSettings
from laif.common.reference import REFERENCE_STARTS
from laif.services.fusion.service import FusionService
from laif.services.fusion.settings import FusionSettings
from laif.services.robot_bridge.config import RobotBridgeSettings
from laif.services.robot_bridge.service import RobotBridgeService
from support.services import ServiceThread
from support.waiting import wait_for

CELL = "clienttest"
SKILL = "curve"


@pytest.fixture()
def operator(
    tmp_path: Path, client_settings: ZenohSettings, open_bus: Callable[[str], Bus]
) -> Iterator[OperatorClient]:
    """A client of a running robot bridge and fusion service, both ready."""
    fusion = FusionSettings(
        cell=CELL,
        skill=SKILL,
        store_dir=tmp_path / "models",
        zenoh=client_settings,
        end={"max_duration_s": 30.0, "hand_lost_s": 0.0, "at_model_duration": False, "on_data": False},
    )
    with (
        ServiceThread(RobotBridgeService, RobotBridgeSettings(cell=CELL, zenoh=client_settings)),
        ServiceThread(FusionService, fusion),
    ):
        client = OperatorClient(open_bus(CELL), SKILL)
        assert wait_for(lambda: {FUSION, ROBOT_BRIDGE} <= client.alive(), 30.0), client.alive()
        yield client


def test_a_started_repetition_is_named_by_number_and_its_events_arrive(operator: OperatorClient) -> None:
    started = operator.start_repetition()
    assert started.repetition == 1
    assert operator.wait_for_event(1, "started", 5.0).skill == SKILL
    assert wait_for(lambda: operator.status(FUSION).details.get("ticks", 0) > 100, 5.0)  # long enough to train
    stopped = operator.stop_repetition()
    assert stopped.repetition == 1
    assert operator.wait_for_event(1, "stopped", 5.0).event == "stopped"
    trained = operator.wait_for_event(1, "trained", 10.0)
    assert trained.stats is not None and operator.model(1).stats == trained.stats
    # The next start gets the next number; waiting for the model of an aborted repetition says why there is none.
    assert operator.start_repetition().repetition == 2
    assert operator.abort_repetition().repetition == 2
    with pytest.raises(OperatorError, match="repetition 2 was aborted: operator abort") as aborted:
        operator.wait_for_event(2, "trained", 5.0)
    assert aborted.value.service == FUSION and aborted.value.key == keys.REPETITION_EVENT.key(CELL)


def test_a_refused_command_raises_naming_the_service_the_key_and_the_reason(operator: OperatorClient) -> None:
    with pytest.raises(OperatorError) as refused:
        operator.stop_repetition()
    assert refused.value.service == FUSION and refused.value.key == keys.REPETITION_COMMAND.key(CELL)
    assert "no repetition is running" in refused.value.reason and "stop refused" in str(refused.value)
    operator.start_repetition()
    with pytest.raises(OperatorError, match="repetition 1 is already running"):
        operator.start_repetition()
    operator.abort_repetition()
    # Inside the joint-limit margin (a valid message): the bridge refuses the move.
    with pytest.raises(OperatorError, match="move_to refused") as outside:
        operator.move_to((6.27, *REFERENCE_STARTS[0][1:]), timeout_s=5.0)
    assert outside.value.service == ROBOT_BRIDGE and outside.value.key == keys.ROBOT_COMMAND.key(CELL)


def test_an_event_that_does_not_come_raises_after_the_timeout(operator: OperatorClient) -> None:
    with pytest.raises(OperatorError, match="no 'trained' event for repetition 7 within 0 s"):
        operator.wait_for_event(7, "trained", 0.2)


def test_move_to_returns_with_the_robot_there_and_at_rest(operator: OperatorClient) -> None:
    target = np.array(REFERENCE_STARTS[0]) + np.array([0.05, -0.03, 0.0, 0.0, 0.0, 0.02])
    operator.move_to(tuple(target), timeout_s=20.0)
    state = operator.latest_state()
    assert state is not None and state.mode != "moving"
    np.testing.assert_allclose(state.joint_positions_rad, target, atol=1e-3)
    assert max(map(abs, state.joint_velocities_rad_s)) < 1e-3
    # Without joints: back to the bridge's start configuration.
    operator.move_to(timeout_s=20.0)
    state = operator.latest_state()
    assert state is not None
    np.testing.assert_allclose(state.joint_positions_rad, REFERENCE_STARTS[0], atol=1e-3)
    assert operator.stop_robot().ok and operator.resume().ok


def test_statuses_list_every_ready_service(operator: OperatorClient) -> None:
    statuses = operator.statuses()
    assert {FUSION, ROBOT_BRIDGE} <= set(statuses)
    assert all(statuses[name].state == "running" for name in (FUSION, ROBOT_BRIDGE))
    assert operator.status(FUSION).settings["skill"] == SKILL
    with pytest.raises(OperatorError, match="no reply") as missing:
        operator.status("nobody", timeout_s=0.3)
    assert missing.value.service == "nobody"
