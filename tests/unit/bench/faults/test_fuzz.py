"""The fault benchmark's fuzzer: hostile payloads of every message type."""

from __future__ import annotations

import random

from laif.bench.faults.fuzz import MODELS, hostile, valid_examples
from laif.common.errors import LaifError

# -- the fuzzer's inputs -----------------------------------------------------------------------------


def test_fuzz_payloads_are_never_messages_the_pipeline_would_act_on() -> None:
    rng = random.Random(1)
    examples = valid_examples("lab1")
    for kind in MODELS:
        refused_commands = 0
        for _ in range(400):
            payload = hostile(kind, examples[kind], rng, rng.random() < 0.01, "demonstration")
            try:
                message = MODELS[kind].decode(payload)
            except LaifError:
                continue
            # Valid messages only where they must be refused by the receiver.
            assert kind in ("robot_command", "repetition_command"), (kind, payload[:200])
            if kind == "robot_command":
                assert max(abs(q) for q in message.joint_positions_rad) > 6.23  # inside the limit margin
            else:
                assert message.skill != "demonstration" and message.action != "start"
            refused_commands += 1
        assert refused_commands < 400
