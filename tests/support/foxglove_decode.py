"""Decode Foxglove protobuf payloads in Python with the schema the channel carries (tests only).

The descriptor comes from the channel's schema record (a ``FileDescriptorSet``),
as Foxglove's own readers do; nothing is taken from the writer's code.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory


@lru_cache(maxsize=64)
def _message_class(schema_name: str, schema_data: bytes) -> Any:
    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def decode(schema_name: str, schema_data: bytes, data: bytes) -> dict[str, Any]:
    """One protobuf message as a dict (field names as in the .proto, defaults included)."""
    message = _message_class(schema_name, bytes(schema_data)).FromString(bytes(data))
    return json_format.MessageToDict(
        message, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )
