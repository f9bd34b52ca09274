"""Every Zenoh key expression of the pipeline, in one place, with the message it carries.

Keys live under ``laif/<cell>/``: one cell is one robot work cell, so several
cells can share a Zenoh network. ``{name}`` placeholders are filled by
:func:`Topic.key`; :data:`TOPICS` is the registry the services, the recorder
and the docs use.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

from laif.common.errors import SettingsError
from laif.common.messages import (
    CameraTwistCommand,
    CommandReply,
    CompressedImage,
    FingertipObservation,
    FusionEstimate,
    GroundTruthPoint,
    Message,
    ModelIndex,
    ModelRecord,
    RepetitionCommand,
    RepetitionEvent,
    RobotCommand,
    RobotState,
    ServiceStatus,
)


class Service(StrEnum):
    """The name of each process on the bus: the ``{service}`` of its status and liveliness keys."""

    PERCEPTION = "perception"
    FUSION = "fusion"
    VIEWPOINT = "viewpoint"
    ROBOT_BRIDGE = "robot-bridge"
    VIZ = "viz"
    ROUTER = "router"


_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")
_PLACEHOLDER = re.compile(r"\{(\w+)\}")


@dataclass(frozen=True)
class Topic:
    """A key expression template and the message model on it.

    ``kind`` is ``"publish"`` for streams and ``"query"`` for queryables;
    queryables take ``model`` as the request payload (``None``: no payload)
    and answer with ``reply``.
    """

    name: str
    template: str
    model: type[Message] | None
    kind: Literal["publish", "query", "liveliness"] = "publish"
    reply: type[Message] | None = None
    doc: str = ""

    def key(self, cell: str, **fields: str | int) -> str:
        """The concrete key, e.g. ``laif/lab1/perception/cam0/fingertip``.

        Raises :class:`SettingsError` for a chunk that is not a plain name
        (no ``/``, ``*``, ``$``, spaces), so a bad cell or camera name in the
        settings cannot subscribe to someone else's keys.
        """
        values = {"cell": cell, **{k: str(v) for k, v in fields.items()}}
        for placeholder, value in values.items():
            if not _CHUNK.match(value):
                raise SettingsError(f"key chunk {placeholder}={value!r} must match {_CHUNK.pattern}")
        try:
            return self.template.format(**values)
        except KeyError as exc:
            raise SettingsError(f"topic {self.name} needs {exc.args[0]!r} to form its key") from None

    def pattern(self, cell: str = "*") -> str:
        """The key expression matching every instance (placeholders become ``*``)."""
        return _PLACEHOLDER.sub("*", self.template.replace("{cell}", cell))


PREFIX = "laif/{cell}"

FINGERTIP = Topic(
    "fingertip",
    PREFIX + "/perception/{camera}/fingertip",
    FingertipObservation,
    doc="Fingertip observations of one camera, camera frame.",
)
GROUND_TRUTH = Topic(
    "ground_truth",
    PREFIX + "/perception/{camera}/ground_truth",
    GroundTruthPoint,
    doc="Simulated fingertip ground truth, world frame (evaluation only).",
)
PREVIEW = Topic(
    "preview",
    PREFIX + "/perception/{camera}/preview",
    CompressedImage,
    doc="Annotated JPEG preview of one camera (low rate, Foxglove CompressedImage shape).",
)
ROBOT_STATE = Topic(
    "robot_state", PREFIX + "/robot/state", RobotState, doc="Joint state and camera pose from the robot loop."
)
TWIST = Topic("twist", PREFIX + "/robot/cmd/twist", CameraTwistCommand, doc="Camera twist commands, world frame.")
JOG = Topic(
    "jog",
    PREFIX + "/robot/cmd/jog",
    CameraTwistCommand,
    doc="The operator's jog twists, world frame; while fresh they take precedence over the viewpoint's.",
)
ROBOT_COMMAND = Topic(
    "robot_command",
    PREFIX + "/robot/cmd",
    RobotCommand,
    kind="query",
    reply=CommandReply,
    doc="Move to a joint configuration, stop, resume.",
)
ESTIMATE = Topic("estimate", PREFIX + "/fusion/estimate", FusionEstimate, doc="Fused estimate per tick (decimated).")
REPETITION_EVENT = Topic(
    "repetition_event", PREFIX + "/fusion/event", RepetitionEvent, doc="Repetition lifecycle events."
)
REPETITION_COMMAND = Topic(
    "repetition_command",
    PREFIX + "/fusion/cmd",
    RepetitionCommand,
    kind="query",
    reply=CommandReply,
    doc="Start, stop or abort a repetition.",
)
MODEL_INDEX = Topic(
    "model_index",
    PREFIX + "/model",
    None,
    kind="query",
    reply=ModelIndex,
    doc="List the stored skills and repetitions.",
)
MODEL = Topic(
    "model",
    PREFIX + "/model/{skill}/{repetition}",
    None,
    kind="query",
    reply=ModelRecord,
    doc="One stored repetition's DMP and P(t).",
)
STATUS = Topic(
    "status",
    PREFIX + "/status/{service}",
    None,
    kind="query",
    reply=ServiceStatus,
    doc="A service's counters and settings.",
)
ALIVE = Topic(
    "alive", PREFIX + "/alive/{service}", None, kind="liveliness", doc="Liveliness token of a running service."
)

TOPICS: tuple[Topic, ...] = (
    FINGERTIP,
    GROUND_TRUTH,
    PREVIEW,
    ROBOT_STATE,
    TWIST,
    JOG,
    ROBOT_COMMAND,
    ESTIMATE,
    REPETITION_EVENT,
    REPETITION_COMMAND,
    MODEL_INDEX,
    MODEL,
    STATUS,
    ALIVE,
)


def _template_regex(template: str) -> re.Pattern[str]:
    parts = _PLACEHOLDER.split(template)
    # split() alternates literal text and placeholder names.
    regex = "".join(re.escape(part) if i % 2 == 0 else r"[^/]+" for i, part in enumerate(parts))
    return re.compile("^" + regex + "$")


_PUBLISHED = [(topic, _template_regex(topic.template)) for topic in TOPICS if topic.kind == "publish"]


def topic_for_key(key: str) -> Topic | None:
    """The published topic whose template matches a concrete ``key``, or ``None``."""
    for topic, regex in _PUBLISHED:
        if regex.match(key):
            return topic
    return None


def cell_of(key: str) -> str:
    """The cell chunk of a ``laif/<cell>/...`` key; ``""`` for any other key."""
    parts = key.split("/", 2)
    return parts[1] if len(parts) == 3 and parts[0] == "laif" else ""
