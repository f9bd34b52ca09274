"""The Foxglove client checks of tests/node/ (through tests/support/node_clients.py) pass on the SDK's own messages and
fail on broken ones: MCAP files written the way our recorder writes them, and a live foxglove SDK server."""

from __future__ import annotations

import base64
import json
import math
import threading
from collections.abc import Iterator
from pathlib import Path

import foxglove
import foxglove.messages as fm
import pytest
from mcap.writer import Writer
from pydantic import BaseModel

from support.node_clients import NodeCheckFailed, check_mcap, check_ws


class VizMetrics(BaseModel):
    """A stand-in for laif's metrics message: a pydantic (draft 2020-12) JSON schema."""

    t: float
    log_det_p: float
    nees: float | None = None
    phase: str


METRICS_SCHEMA = json.dumps(VizMetrics.model_json_schema()).encode()
IMAGE_SCHEMA = json.dumps(
    {
        "type": "object",
        "properties": {
            "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    }
).encode()
JPEG = b"\xff\xd8\xff\xe0fake jpeg\xff\xd9"


def _transform(i: int) -> fm.FrameTransform:
    return fm.FrameTransform(
        timestamp=fm.Timestamp(sec=100 + i, nsec=5),
        parent_frame_id="world",
        child_frame_id="tool0",
        translation=fm.Vector3(x=0.1 * i, y=0.2, z=0.3),
        rotation=fm.Quaternion(x=0, y=0, z=0.3827, w=0.9239),
    )


def _transforms(i: int) -> fm.FrameTransforms:
    return fm.FrameTransforms(transforms=[_transform(i)])


def _ellipsoid(i: int, x: float = 0.5) -> fm.SceneUpdate:
    """A covariance ellipsoid as the viz draws it: a SpherePrimitive with per-axis size and an orientation."""
    sphere = fm.SpherePrimitive(
        pose=fm.Pose(position=fm.Vector3(x=x, y=0.0, z=0.2), orientation=fm.Quaternion(x=0.1, y=0.2, z=0.3, w=0.927)),
        size=fm.Vector3(x=0.02, y=0.05, z=0.1),
        color=fm.Color(r=0.2, g=0.6, b=1.0, a=0.4),
    )
    return fm.SceneUpdate(
        deletions=[fm.SceneEntityDeletion(timestamp=fm.Timestamp(sec=100 + i), type=fm.SceneEntityDeletionType.All)],
        entities=[
            fm.SceneEntity(
                timestamp=fm.Timestamp(sec=100 + i),
                frame_id="world",
                id="target",
                lifetime=fm.Duration(sec=1, nsec=500),
                spheres=[sphere],
            )
        ],
    )


def _image(i: int) -> fm.CompressedImage:
    return fm.CompressedImage(timestamp=fm.Timestamp(sec=100 + i), frame_id="camera", data=JPEG, format="jpeg")


def _metrics(i: int) -> bytes:
    metrics = VizMetrics(t=0.1 * i, log_det_p=-3.5 + i, nees=None if i % 2 else 1.2, phase="observe")
    return metrics.model_dump_json().encode()


def _image_json(i: int, data: str | None = None) -> bytes:
    return json.dumps(
        {
            "timestamp": {"sec": 100 + i, "nsec": 0},
            "frame_id": "camera",
            "data": base64.b64encode(JPEG).decode() if data is None else data,
            "format": "jpeg",
        }
    ).encode()


class _Mcap:
    """An MCAP file written as the recorder does (python mcap Writer, foxglove SDK schemas and encoders)."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.writer = Writer(self.file)
        self.writer.start(profile="", library="laif-test")
        self.time = 0

    def channel(self, topic: str, schema_name: str, schema_encoding: str, schema: bytes, encoding: str) -> int:
        schema_id = self.writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema)
        return self.writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id)

    def protobuf(self, topic: str, message_class: type, name: str | None = None) -> int:
        schema = message_class.get_schema()
        return self.channel(topic, name or schema.name, schema.encoding, schema.data, "protobuf")

    def add(self, channel: int, data: bytes) -> None:
        self.time += 1_000_000
        self.writer.add_message(channel, log_time=self.time, publish_time=self.time, data=data)

    def close(self) -> None:
        self.writer.finish()
        self.file.close()


def test_check_mcap_passes_on_our_messages(tmp_path: Path) -> None:
    mcap = _Mcap(tmp_path / "good.mcap")
    tf = mcap.protobuf("/tf", fm.FrameTransforms)
    scene = mcap.protobuf("/model/covariance", fm.SceneUpdate)
    image = mcap.protobuf("/camera/image", fm.CompressedImage)
    metrics = mcap.channel("/metrics", "laif.VizMetrics", "jsonschema", METRICS_SCHEMA, "json")
    image_json = mcap.channel("/camera/image_json", "foxglove.CompressedImage", "jsonschema", IMAGE_SCHEMA, "json")
    for i in range(4):
        mcap.add(tf, _transforms(i).encode())
        mcap.add(scene, _ellipsoid(i).encode())
        mcap.add(image, _image(i).encode())
        mcap.add(metrics, _metrics(i))
        mcap.add(image_json, _image_json(i))
    mcap.close()

    report = check_mcap(tmp_path / "good.mcap")

    assert report["ok"] and report["errors"] == []
    assert set(report["topics"]) == {"/tf", "/model/covariance", "/camera/image", "/metrics", "/camera/image_json"}
    for topic, entry in report["topics"].items():
        assert (entry["messages"], entry["decoded"], entry["errors"]) == (4, 4, []), topic
        assert entry["checked"], topic
    assert report["topics"]["/model/covariance"]["schema"] == "foxglove.SceneUpdate"
    assert report["topics"]["/metrics"]["schema_encoding"] == "jsonschema"


def test_check_mcap_fails_on_broken_messages_and_schemas(tmp_path: Path) -> None:
    mcap = _Mcap(tmp_path / "bad.mcap")
    good = mcap.protobuf("/tf", fm.FrameTransforms)
    garbage = mcap.protobuf("/garbage", fm.FrameTransforms)
    renamed = mcap.protobuf("/renamed", fm.FrameTransform, name="foxglove.SceneUpdate")
    bad_enum = mcap.protobuf("/bad_enum", fm.SceneUpdate)
    nan = mcap.protobuf("/nan", fm.SceneUpdate)
    metrics = mcap.channel("/metrics", "laif.VizMetrics", "jsonschema", METRICS_SCHEMA, "json")
    schema_no_base64 = json.dumps({"type": "object", "properties": {"data": {"type": "string"}}}).encode()
    no_base64 = mcap.channel("/image_no_base64", "foxglove.CompressedImage", "jsonschema", schema_no_base64, "json")
    not_base64 = mcap.channel("/image_not_base64", "foxglove.CompressedImage", "jsonschema", IMAGE_SCHEMA, "json")
    for i in range(3):
        mcap.add(good, _transforms(i).encode())
        mcap.add(garbage, b"\xff\xff\xff\xff\xff\xff\xff\xff" if i == 1 else _transforms(i).encode())
        mcap.add(renamed, _transform(i).encode())
        # SceneUpdate{deletions: [SceneEntityDeletion{type: 7}]}: protobufjs decodes it, the enum has 0 and 1 only.
        mcap.add(bad_enum, b"\x0a\x02\x10\x07")
        mcap.add(nan, _ellipsoid(i, x=math.nan).encode())
        mcap.add(metrics, json.dumps({"t": "soon", "log_det_p": 1.0, "phase": "observe"}).encode())
        mcap.add(no_base64, _image_json(i))
        mcap.add(not_base64, _image_json(i, data="not base64!"))
    mcap.close()

    with pytest.raises(NodeCheckFailed) as failed:
        check_mcap(tmp_path / "bad.mcap")

    report = failed.value.report
    assert report is not None and not report["ok"] and failed.value.returncode == 1
    topics = report["topics"]
    assert topics["/tf"]["errors"] == [] and topics["/tf"]["decoded"] == 3
    assert topics["/garbage"]["decoded"] == 2 and topics["/garbage"]["failed"] == 1
    assert "decode:" in topics["/garbage"]["errors"][0]
    assert any("schema:" in e for e in topics["/renamed"]["errors"]), topics["/renamed"]
    assert topics["/bad_enum"]["failed"] == 3 and "enum SceneEntityDeletionType" in topics["/bad_enum"]["errors"][0]
    assert topics["/nan"]["failed"] == 3 and "not finite" in topics["/nan"]["errors"][0]
    assert topics["/metrics"]["failed"] == 3 and "jsonschema" in topics["/metrics"]["errors"][0]
    assert any("contentEncoding: base64" in e for e in topics["/image_no_base64"]["errors"])
    assert topics["/image_not_base64"]["failed"] == 3
    assert any("base64" in e for e in topics["/image_not_base64"]["errors"])


class _Server:
    """A foxglove SDK WebSocket server logging on its channels every 20 ms from a thread."""

    def __init__(self) -> None:
        self.context = foxglove.Context()
        self.server = foxglove.start_server(host="127.0.0.1", port=0, context=self.context)
        self.url = f"ws://127.0.0.1:{self.server.port}"
        self.channels: list[tuple[foxglove.Channel, object]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def channel(self, topic: str, schema: foxglove.Schema, encoding: str, message) -> None:
        """message: the bytes to log, from message(i)."""
        self.channels.append(
            (foxglove.Channel(topic, schema=schema, message_encoding=encoding, context=self.context), message)
        )

    def _run(self) -> None:
        i = 0
        while not self.stop.wait(0.02):
            for channel, message in self.channels:
                channel.log(message(i))
            i += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.server.stop()


@pytest.fixture
def server() -> Iterator[_Server]:
    server = _Server()
    yield server
    server.close()


def _add_good_channels(server: _Server) -> None:
    server.channel("/tf", fm.FrameTransforms.get_schema(), "protobuf", lambda i: _transforms(i).encode())
    server.channel("/model/covariance", fm.SceneUpdate.get_schema(), "protobuf", lambda i: _ellipsoid(i).encode())
    server.channel(
        "/metrics",
        foxglove.Schema(name="laif.VizMetrics", encoding="jsonschema", data=METRICS_SCHEMA),
        "json",
        _metrics,
    )


def test_check_ws_passes_on_a_live_server(server: _Server) -> None:
    _add_good_channels(server)
    server.thread.start()

    report = check_ws(server.url, seconds=3.0, min_per_channel=10)

    assert report["ok"] and report["subprotocol"] == "foxglove.sdk.v1"
    assert set(report["topics"]) == {"/tf", "/model/covariance", "/metrics"}
    for topic, entry in report["topics"].items():
        assert entry["messages"] >= 10 and entry["decoded"] == entry["messages"] and entry["errors"] == [], topic
        assert 0 <= entry["first_receive_ms"] < 3000, topic


def test_check_ws_fails_on_broken_or_silent_channels(server: _Server) -> None:
    _add_good_channels(server)
    server.channel("/garbage", fm.SceneUpdate.get_schema(), "protobuf", lambda i: b"\xff" * 9)
    server.channel(
        "/bad_metrics",
        foxglove.Schema(name="laif.VizMetrics", encoding="jsonschema", data=METRICS_SCHEMA),
        "json",
        lambda i: b'{"t": 1}',
    )
    server.silent = foxglove.Channel(
        "/silent", schema=fm.FrameTransforms.get_schema(), message_encoding="protobuf", context=server.context
    )
    server.thread.start()

    with pytest.raises(NodeCheckFailed) as failed:
        check_ws(server.url, seconds=3.0, min_per_channel=5)

    topics = failed.value.report["topics"]
    assert all(topics[t]["errors"] == [] for t in ("/tf", "/model/covariance", "/metrics")), topics
    assert topics["/garbage"]["messages"] >= 5 and topics["/garbage"]["decoded"] == 0
    assert "decode:" in topics["/garbage"]["errors"][0]
    assert topics["/bad_metrics"]["failed"] == topics["/bad_metrics"]["messages"] >= 5
    assert topics["/silent"]["messages"] == 0 and "expected at least 5" in topics["/silent"]["errors"][0]


def test_check_ws_fails_without_a_server() -> None:
    with pytest.raises(NodeCheckFailed) as failed:
        check_ws("ws://127.0.0.1:9", seconds=0.5)
    assert failed.value.returncode == 2 and "no connection" in failed.value.report["errors"][0]


def test_check_mcap_compares_the_descriptor_with_the_official_definition(tmp_path: Path) -> None:
    descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
    descriptors = descriptor_pb2.FileDescriptorSet.FromString(fm.SceneUpdate.get_schema().data)
    for file in descriptors.file:
        for message in file.message_type:
            for field in message.field:
                if (message.name, field.name) == ("SpherePrimitive", "size"):
                    field.name = "scale"  # a field Foxglove does not know, and its own field missing
                if (message.name, field.name) == ("Vector3", "x"):
                    field.type = descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT  # float64 in the official schema
    mcap = _Mcap(tmp_path / "descriptor.mcap")
    scene = mcap.channel("/scene", "foxglove.SceneUpdate", "protobuf", descriptors.SerializeToString(), "protobuf")
    mcap.add(scene, fm.SceneUpdate(entities=[fm.SceneEntity(id="e", frame_id="world")]).encode())
    mcap.close()

    with pytest.raises(NodeCheckFailed) as failed:
        check_mcap(tmp_path / "descriptor.mcap")

    errors = failed.value.report["topics"]["/scene"]["errors"]
    assert any(e.endswith("spheres.scale: field not in the official foxglove.SpherePrimitive") for e in errors), errors
    assert any(e.endswith("spheres.size: missing from the descriptor") for e in errors), errors
    assert any(".x: type float, expected float64" in e for e in errors), errors


def test_check_mcap_reads_the_sdk_writer(tmp_path: Path) -> None:
    """foxglove.open_mcap writes compressed chunks: @mcap/support's decompressors read them."""
    context = foxglove.Context()
    writer = foxglove.open_mcap(tmp_path / "sdk.mcap", context=context)
    tf = foxglove.Channel("/tf", schema=fm.FrameTransforms.get_schema(), message_encoding="protobuf", context=context)
    metrics = foxglove.Channel(
        "/metrics",
        message_encoding="json",
        context=context,
        schema=foxglove.Schema(name="laif.VizMetrics", encoding="jsonschema", data=METRICS_SCHEMA),
    )
    for i in range(50):
        tf.log(_transforms(i).encode())
        metrics.log(_metrics(i))
    writer.close()

    report = check_mcap(tmp_path / "sdk.mcap")

    assert report["library"].startswith("foxglove-sdk-python")
    assert {topic: entry["decoded"] for topic, entry in report["topics"].items()} == {"/tf": 50, "/metrics": 50}
