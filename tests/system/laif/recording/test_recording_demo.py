"""The demo records its session; the recording re-fuses (offline and replayed live) into the identical models."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest

from laif.cli import main as laif_main
from laif.common import keys
from laif.common.bus import ZenohSettings, open_session
from laif.common.recording import McapFile
from laif.demo.run import CELL, SKILL, DemoOptions, run_demo
from laif.recording.fuse import recorded_fusion_settings
from laif.recording.replay import Replayer
from laif.services.fusion.service import FusionService
from laif.services.fusion.settings import FusionSettings
from laif.viz.export import VIZ_KIND
from laif.viz.topics import VIZ_TOPICS
from support.bus import alive_tokens, subscribed
from support.node_clients import check_mcap
from support.services import ServiceThread
from support.waiting import wait_for

# Every test here reads a recording of the whole demo, run once by the fixture.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded_demo")
    run_demo(DemoOptions(out=out, reps=2, experiments=("no_occlusion",), path_duration_s=2.0), lambda _m: None)
    return out / "no_occlusion"


def live_models(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((folder / SKILL).glob("rep_*.json"))}


def test_the_demo_run_folder_holds_a_complete_recording_of_the_session(demo: Path) -> None:
    file = McapFile(demo / "session.mcap")
    info = file.info()
    assert info["complete"] and not info["problems"]
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    for key in (
        keys.ROBOT_STATE.key(CELL),
        keys.FINGERTIP.key(CELL, camera="cam0"),
        keys.ESTIMATE.key(CELL),
        keys.REPETITION_EVENT.key(CELL),
        keys.MODEL.key(CELL, skill=SKILL, repetition=2),
    ):
        assert counts.get(key), key
    rate = next(c["rate_hz"] for c in info["channels"] if c["topic"] == keys.ROBOT_STATE.key(CELL))
    assert 400 < rate < 550
    events = [m.decode().event for m in file.messages([keys.REPETITION_EVENT.key(CELL)])]  # type: ignore[attr-defined]
    assert events == ["started", "stopped", "trained"] * 2
    assert set(info["services"]) == {"fusion", "perception", "robot-bridge", "viewpoint"}
    fusion = file.metadata_dict("laif.service.fusion")
    assert fusion is not None and json.loads(fusion["settings"])["skill"] == SKILL
    validators: dict[int, jsonschema.protocols.Validator] = {}
    for message in file.messages():
        channel = message.channel
        if channel.kind == VIZ_KIND:
            continue  # protobuf: decoded by the official TypeScript reader below
        if channel.id not in validators:
            schema = json.loads(channel.schema_data)
            validators[channel.id] = jsonschema.validators.validator_for(schema)(schema)
        validators[channel.id].validate(json.loads(message.data))
    scene = {c.topic for c in file.channels.values() if c.kind == VIZ_KIND}
    # Recorded live: it opens in Foxglove as a scene (no occluder in this experiment).
    assert scene == {t.topic for t in VIZ_TOPICS} - {"/occluder"}
    assert len(validators) + len(scene) == len(info["channels"])
    report = check_mcap(demo / "session.mcap")
    assert all(entry["failed"] == 0 and entry["decoded"] == entry["messages"] for entry in report["topics"].values())


def test_fuse_reproduces_the_live_models_bit_for_bit(
    demo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert laif_main(["fuse", str(demo / "session.mcap"), "-o", str(tmp_path / "fused"), "--check"]) == 0
    assert capsys.readouterr().out.count("identical to the live model") == 2
    assert live_models(tmp_path / "fused") == live_models(demo / "models") and len(live_models(demo / "models")) == 2


def test_the_recording_replayed_into_a_fresh_fusion_service_gives_the_identical_models(
    demo: Path, tmp_path: Path, client_settings: ZenohSettings
) -> None:
    """Follow mode applies the live run's late-arrival decisions (the replayer puts the recorded fusion status
    listing them before each repetition's start) and ends each repetition at its recorded stop, as laif fuse
    does: the models are the live ones, bit for bit, however fast the replay."""
    file = McapFile(demo / "session.mcap")
    values, _source = recorded_fusion_settings(file, CELL)
    assert values is not None
    replayed = replay_into_fresh_fusion(file, values, tmp_path / "replayed", client_settings)
    assert replayed == live_models(demo / "models") and len(replayed) == 2


def replay_into_fresh_fusion(
    file: McapFile, values: dict, store: Path, client_settings: ZenohSettings
) -> dict[str, bytes]:
    settings = FusionSettings(**{**values, "store_dir": store, "zenoh": client_settings, "follow_events": True})
    with ServiceThread(FusionService, settings), open_session(client_settings) as session:
        alive = keys.ALIVE.key(CELL, service="fusion")
        assert wait_for(lambda: bool(alive_tokens(session, alive)))  # ready
        # And listening to what is replayed, before the replay starts.
        for key in (
            keys.ROBOT_STATE.key(CELL),
            keys.FINGERTIP.key(CELL, camera="cam0"),
            keys.REPETITION_EVENT.key(CELL),
        ):
            assert subscribed(session, key), key
        # As fast as possible: nothing depends on the replay's timing (the live run's late arrivals and stops are
        # the recorded ones, as in laif fuse).
        stats = Replayer(
            session,
            file,
            speed=0.0,
            key_exprs=[keys.ROBOT_STATE.key(CELL), keys.FINGERTIP.pattern(CELL), keys.REPETITION_EVENT.key(CELL)],
        ).run()
        assert stats.fusion_decisions == 2  # each repetition's recorded late arrivals, put before its start
        assert wait_for(lambda: len(live_models(store)) >= 2, 30.0, poll_s=0.05)
    return live_models(store)
