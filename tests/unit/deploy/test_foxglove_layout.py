"""The shipped Foxglove layout (``deploy/foxglove/laif.json``) fits the channels of ``laif.viz.topics``.

The file is what the Foxglove app's "Import from file" accepts: ``configById``
(panel id -> config), ``globalVariables``, ``userNodes``, ``playbackConfig``
and ``layout``, a mosaic tree whose leaves are panel ids (``Type!name``).
A renamed topic in ``topics.py`` would leave a panel silently empty; these
checks catch it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest

from laif.deploy import DEPLOY
from laif.viz.topics import VIZ_TOPICS

LAYOUT = DEPLOY / "foxglove" / "laif.json"

#: Keys whose value is a map keyed by topic name.
TOPIC_MAPS = {"topics", "annotations", "syncedTopics"}
#: Keys whose value is a message path (``/topic.field``): the topic is the part before the first '.'.
PATH_KEYS = {"value", "topicPath", "xValuePath", "timestampPath"}
# Any other key naming a topic (the 3D panel's ``cameraInfoTopic``, the Image panel's ``imageTopic`` and
# ``calibrationTopic``, the Log panel's ``topicToRender``, ...) holds one topic name.
#: Subtrees naming topics that a panel publishes on (the 3D panel's click-to-publish defaults), not ones it reads.
IGNORED = {"publish"}


def _layout() -> dict[str, Any]:
    return json.loads(LAYOUT.read_text(encoding="utf-8"))


def _tree_ids(node: Any, config_by_id: dict[str, Any]) -> Iterator[str]:
    """The panel ids of a mosaic tree, those inside Tab panels included."""
    if node is None:
        return
    if isinstance(node, str):
        yield node
        if node.startswith("Tab!"):
            for tab in config_by_id.get(node, {}).get("tabs", []):
                yield from _tree_ids(tab.get("layout"), config_by_id)
        return
    assert isinstance(node, dict) and {"first", "second", "direction"} <= node.keys(), node
    assert node["direction"] in ("row", "column"), node
    assert 0 < node.get("splitPercentage", 50) < 100, node
    yield from _tree_ids(node["first"], config_by_id)
    yield from _tree_ids(node["second"], config_by_id)


def _path_topic(path: str) -> str:
    """The topic of a message path: ``/metrics.log_det_p`` -> ``/metrics`` (a quoted topic, ``"/a.b".x``, too)."""
    if path.startswith('"'):
        return path[1 : path.index('"', 1)]
    return path.split(".", 1)[0].split("{", 1)[0].split("[", 1)[0]


def _named_topics(node: Any) -> Iterator[tuple[str, str]]:
    """(where, topic) for every topic a config names."""
    if isinstance(node, list):
        for item in node:
            yield from _named_topics(item)
        return
    if not isinstance(node, dict):
        return
    for key, value in node.items():
        if key in IGNORED:
            continue
        if key in TOPIC_MAPS and isinstance(value, dict):
            yield from ((key, topic) for topic in value)
        elif isinstance(value, str) and value.startswith("/"):
            if key in PATH_KEYS:
                yield key, _path_topic(value)
            elif "topic" in key.lower():
                yield key, value
        yield from _named_topics(value)


def test_the_layout_parses_with_the_import_format() -> None:
    layout = _layout()
    assert {"configById", "globalVariables", "userNodes", "layout"} <= layout.keys()
    assert isinstance(layout["configById"], dict) and layout["configById"]
    assert isinstance(layout["globalVariables"], dict) and isinstance(layout["userNodes"], dict)


def test_every_panel_in_the_tree_has_a_config_and_every_config_a_place_in_the_tree() -> None:
    layout = _layout()
    config_by_id = layout["configById"]
    ids = list(_tree_ids(layout["layout"], config_by_id))
    assert len(ids) == len(set(ids)), ids
    assert set(ids) == set(config_by_id)
    for panel in ids:
        kind, _, name = panel.partition("!")
        assert kind and name, panel


def test_every_topic_named_is_a_viz_topic() -> None:
    known = {topic.topic for topic in VIZ_TOPICS}
    named = [
        (panel, where, topic)
        for panel, config in _layout()["configById"].items()
        for where, topic in _named_topics(config)
    ]
    assert named, "no topic found: the scan is broken"
    unknown = [entry for entry in named if entry[2] not in known]
    assert not unknown, f"topics not in laif.viz.topics: {unknown}"


@pytest.mark.parametrize(
    "topic", ["/tf", "/robot", "/paths", "/ellipsoids", "/occluder", "/camera/calibration", "/camera/image"]
)
def test_the_3d_panel_shows_the_scene_in_the_base_frame(topic: str) -> None:
    [three_d] = [config for panel, config in _layout()["configById"].items() if panel.startswith("3D!")]
    assert three_d["followTf"] == "base"
    assert three_d["topics"][topic]["visible"] is True
