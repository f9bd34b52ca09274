"""``laif schemas``: the key registry and each message's JSON schema (pydantic's, as written to MCAP)."""

from __future__ import annotations

import argparse
import json

from laif.common.keys import TOPICS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the schemas as one JSON object")
    parser.add_argument("--cell", default="<cell>", help="cell name shown in the keys")


def main(args: argparse.Namespace) -> int:
    if args.json:
        out = {
            topic.name: {
                "key": topic.template,
                "kind": topic.kind,
                "schema": topic.model.model_json_schema() if topic.model else None,
                "reply_schema": topic.reply.model_json_schema() if topic.reply else None,
            }
            for topic in TOPICS
        }
        print(json.dumps(out, indent=2))
        return 0
    for topic in TOPICS:
        carried = " -> ".join(m.__name__ for m in (topic.model, topic.reply) if m is not None) or "-"
        print(f"{topic.template.replace('{cell}', args.cell):48s} {topic.kind:10s} {carried:36s} {topic.doc}")
    return 0
