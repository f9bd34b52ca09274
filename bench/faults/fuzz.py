"""Malformed and hostile messages to every key of the lab (``python -m laif.bench.faults fuzz``, on a host)."""

from __future__ import annotations

import json
import random
import time
from pathlib import Path
from typing import Any

import zenoh

from laif.bench.faults.attacks import client_config
from laif.common import keys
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
)
from laif.common.reference import REFERENCE_STARTS, ZED2_HD720_PINHOLE


def valid_examples(cell: str) -> dict[str, dict[str, Any]]:
    """A valid JSON document per message kind, as a base for the mutations."""
    now = time.time_ns()
    intrinsics = ZED2_HD720_PINHOLE.model_dump(mode="json")
    eye = [[1e-4, 0.0, 0.0], [0.0, 1e-4, 0.0], [0.0, 0.0, 1e-4]]
    return {
        "twist": {
            "schema_version": 1,
            "stamp_ns": now,
            "frame_id": "base",
            "linear_m_s": [0.0, 0.0, 0.0],
            "angular_rad_s": [0.0, 0.0, 0.0],
            "source_stamp_ns": now,
            "sender": "fuzz",
        },
        "state": {
            "schema_version": 1,
            "stamp_ns": now,
            "frame_id": "base",
            "joint_positions_rad": list(REFERENCE_STARTS[0]),
            "joint_velocities_rad_s": [0.0] * 6,
            "camera_position_m": [0.3, 0.1, 0.5],
            "camera_quat_wxyz": [1.0, 0.0, 0.0, 0.0],
            "mode": "idle",
            "protective_stop": False,
        },
        "fingertip": {
            "schema_version": 1,
            "stamp_ns": now,
            "frame_id": "cam0_optical",
            "camera": "cam0",
            "seq": 1,
            "hand_detected": True,
            "hand_score": 0.9,
            "pixel_uv_px": [640.0, 360.0],
            "depth_m": 0.5,
            "ray_camera": [0.0, 0.0, 1.0],
            "point_camera_m": [0.0, 0.0, 0.5],
            "occluded": False,
            "occluder_boxes": [],
            "intrinsics": intrinsics,
        },
        "event": {
            "schema_version": 1,
            "stamp_ns": now,
            "skill": "fuzz",
            "repetition": 1,
            "event": "started",
            "reason": "fuzz",
        },
        "estimate": {
            "schema_version": 1,
            "stamp_ns": now,
            "frame_id": "base",
            "skill": "fuzz",
            "repetition": 1,
            "tick": 0,
            "t_s": 0.0,
            "position_m": [0.0, 0.0, 0.0],
            "covariance_m2": eye,
            "prediction_m": [0.0, 0.0, 0.0],
            "model_covariance_m2": eye,
            "measurements": 1,
        },
        "robot_command": {
            "schema_version": 1,
            "stamp_ns": now,
            "action": "move_to",
            "joint_positions_rad": list(REFERENCE_STARTS[0]),
            "speed_scale": 1.0,
        },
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


MODELS = {
    "twist": CameraTwistCommand,
    "state": RobotState,
    "fingertip": FingertipObservation,
    "event": RepetitionEvent,
    "estimate": FusionEstimate,
    "robot_command": RobotCommand,
    "repetition_command": RepetitionCommand,
}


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
        if (
            kind == "robot_command"
            and message.action == "move_to"
            and message.joint_positions_rad is not None
            and max(abs(q) for q in message.joint_positions_rad) > 6.23
        ):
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
        return rng.choice(
            [
                b"",
                b"null",
                b"[]",
                b"{}",
                b'"x"',
                b"1e999",
                b'{"schema_version":1}',
                b"\xff\xfe",
                b"[" * 5000 + b"]" * 5000,
                b'{"a":' * 3000 + b"1" + b"}" * 3000,
            ]
        )
    if choice == 2:  # another message's document (wrong schema)
        others = valid_examples("x")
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
        doc[rng.choice(["frame_id", "sender", "reason", "skill", "camera"]) if kind != "state" else "frame_id"] = (
            "x" * rng.choice([129, 600, 20_000])
        )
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
        doc["frame_id"] = rng.choice(["cam0_optical", "tool0", "world2"])  # twists are in the base frame
    elif kind == "state":
        doc["camera_quat_wxyz"] = rng.choice([[2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.0]])
    elif kind == "fingertip":
        choice = rng.randrange(4)
        if choice == 0:
            doc["ray_camera"] = [1.0, 1.0, 1.0]  # not a unit vector
        elif choice == 1:
            doc["depth_m"] = rng.choice([0.0, -1.0])
        elif choice == 2:
            doc["occluder_boxes"] = [
                {"x_min_px": 0, "y_min_px": 0, "x_max_px": 1, "y_max_px": 1, "class_name": "a", "score": 0.5}
            ] * 101
        else:
            doc["intrinsics"]["fx_px"] = -1.0
    elif kind == "event":
        doc["event"] = rng.choice(["exploded", "STARTED", ""])
    elif kind == "estimate":  # covariances that are not symmetric positive definite
        doc["covariance_m2"] = rng.choice(
            [
                [[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
            ]
        )
    elif kind == "robot_command":  # out-of-range joint commands
        choice = rng.randrange(4)
        if choice == 0:
            doc["joint_positions_rad"] = [rng.uniform(6.5, 100.0) * rng.choice([-1, 1]) for _ in range(6)]
        elif choice == 1:
            doc["speed_scale"] = rng.choice([0.0, -1.0, 1.5, 100.0])
        elif choice == 2:  # within [-2 pi, 2 pi] (a valid message) but inside the joint-limit margin: refused
            doc["joint_positions_rad"] = [rng.choice([-1, 1]) * rng.uniform(6.24, 6.28)] + list(REFERENCE_STARTS[0][1:])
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


def fuzz(
    secrets: Path, cell: str, local: str, tls: str, messages: int, seed: int, lab_skill: str = "demonstration"
) -> dict[str, Any]:
    """Send ``messages`` malformed messages to every key, each as the identity allowed to use it.

    Puts go as the key's publisher (so they reach the services' decoders rather
    than stop at the access control); queries as the operator. Hostile but
    valid messages from identities that may not send them (twists, robot
    states and commands as perception) are added on top, for the access control.
    Returns what was sent and the replies the queries got.
    """
    rng = random.Random(seed)
    examples = valid_examples(cell)
    sessions: dict[str, Any] = {}
    try:
        for identity in ("viewpoint", "robot-bridge", "fusion", "operator", "perception"):
            endpoint = tls if identity == "perception" else local
            sessions[identity] = zenoh.open(client_config(secrets, identity, endpoint))
        publishers = {}
        key_of = {
            "twist": keys.TWIST.key(cell),
            "robot_state": keys.ROBOT_STATE.key(cell),
            "fingertip": keys.FINGERTIP.key(cell, camera="cam0"),
            "repetition_event": keys.REPETITION_EVENT.key(cell),
            "estimate": keys.ESTIMATE.key(cell),
            "robot_command": keys.ROBOT_COMMAND.key(cell),
            "repetition_command": keys.REPETITION_COMMAND.key(cell),
        }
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
        for _ in range(queries):
            target = rng.choices(["robot_command", "repetition_command", "model", "status"], [8, 6, 5, 1])[0]
            kind = "robot_command" if target == "robot_command" else "repetition_command"
            if target == "model":
                key = rng.choice(
                    [
                        keys.MODEL_INDEX.key(cell),
                        f"laif/{cell}/model/x/abc",
                        f"laif/{cell}/model/../1",
                        f"laif/{cell}/model/fuzz/99999999999999999999",
                        f"laif/{cell}/model/a/-1",
                        f"laif/{cell}/model/.hidden/1",
                        f"laif/{cell}/model/{lab_skill}/0",
                    ]
                )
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
            spoof_twist.put(
                CameraTwistCommand(
                    stamp_ns=time.time_ns(),
                    frame_id="base",
                    linear_m_s=(0.0, 0.0, 0.0),
                    angular_rad_s=(0.0, 0.0, 0.3),
                    sender="fuzz-spoof",
                ).encode()
            )
            state = dict(examples["state"], stamp_ns=time.time_ns(), mode="idle")
            spoof_state.put(json.dumps(state).encode())
            hostile_sent += 2
            time.sleep(0.002)
        spoof_replies = 0
        for _ in range(5):
            command = RobotCommand(stamp_ns=time.time_ns(), action="move_to", joint_positions_rad=REFERENCE_STARTS[1])
            spoof_replies += sum(
                r.ok is not None
                for r in perception.get(keys.ROBOT_COMMAND.key(cell), payload=command.encode(), timeout=0.3)
            )
            hostile_sent += 1
        return {
            "sent": sent,
            "total": sum(sent.values()),
            "replies": replies,
            "query_seconds": timing,
            "accepted_robot_commands": accepted_robot_commands,
            "hostile_sent": hostile_sent,
            "hostile_command_replies": spoof_replies,
            "seconds": time.monotonic() - started,
        }
    finally:
        for session in sessions.values():
            session.close()
