"""docs/foxglove-layout.json: a valid Foxglove layout over the topics a recording has."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.data.demo import Demo
from calligrax.data.recordings import write_demo

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"
T = 3


def leaves(node) -> list[str]:
    """The panel ids of a layout tree (a panel id, or a split with `first` and `second`)."""
    if isinstance(node, str):
        return [node]
    assert node["direction"] in ("row", "column") and 0 < node.get("splitPercentage", 50) < 100
    return leaves(node["first"]) + leaves(node["second"])


def layout_paths(layout: dict) -> set[str]:
    """Every topic or message path the layout reads: images, 3D topics, plotted fields."""
    found = set()
    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "Image":
            found.add(cfg["imageMode"]["imageTopic"])
        elif kind == "3D":
            found |= set(cfg["topics"])
        elif kind == "Plot":
            found |= {p["value"] for p in cfg["paths"]}
        else:
            raise AssertionError(f"unexpected panel {panel_id}")
    return found


def resolve(payload: dict, fields: str):
    """The value of a Foxglove message path's fields ("pose.position.x", "position[3]")."""
    for name, index in re.findall(r"(\w+)(?:\[(\d+)\])?", fields):
        payload = payload[name]
        if index:
            payload = payload[int(index)]
    return payload


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> dict[str, dict]:
    """topic -> its first message's JSON payload, of a recording with the expert's command."""
    rng = np.random.default_rng(0)
    pose_Tx7 = np.tile(np.float32([0.42, 0.0, 0.01, 1, 0, 0, 0]), (T, 1))
    demo = Demo(
        char="一", style_seed=0, perturbation_seed=0, lighting_scale=0.0, pose_scale=0.0,
        control_hz=20.0, pose_Tx7=pose_Tx7,
        image_TxHxWx3=rng.integers(0, 256, (T, 8, 8, 3), dtype=np.uint8),
        qpos_Tx7=np.zeros((T, 7), np.float32), compression_T=np.zeros(T, np.float32),
        canvas_HxW=np.zeros((4, 4), np.uint8), version="test",
        extra={"expert_pose_Tx7": json.dumps(pose_Tx7.tolist())},
    )  # fmt: skip
    path = write_demo(tmp_path_factory.mktemp("demo") / "a.mcap", demo)
    with open(path, "rb") as f:
        messages = {}
        for _, channel, message in make_reader(f).iter_messages():
            messages.setdefault(channel.topic, json.loads(message.data))
    return messages


def test_the_layout_is_a_foxglove_layout():
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig", "layout"}
    ids = leaves(layout["layout"])
    assert len(ids) == len(set(ids)) and set(ids) == set(layout["configById"])
    for cfg in layout["configById"].values():
        assert cfg["foxglovePanelTitle"]
        for p in cfg.get("paths", []):
            assert p["enabled"] and p["timestampMethod"] == "receiveTime"


def test_the_layout_shows_every_topic_of_a_recording_and_only_those(recorded):
    layout = json.loads(LAYOUT.read_text(encoding="utf-8"))
    paths = layout_paths(layout)
    assert {p.split(".")[0] for p in paths} == set(recorded)
    for p in paths:
        topic, _, fields = p.partition(".")
        if fields:  # a plotted number in the recording's messages
            value = resolve(recorded[topic], fields)
            assert isinstance(value, float | int) and not isinstance(value, bool), p
