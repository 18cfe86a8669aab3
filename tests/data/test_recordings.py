"""Tests of calligrax.data.recordings: MCAP demonstrations, their reader and checker."""

from __future__ import annotations

import base64
import dataclasses
import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import calligrax
from calligrax.data import demo as data_demo
from calligrax.data import schemas as data_schemas
from calligrax.data.demo import Demo, demo_path
from calligrax.data.folders import check_dir, read_dir
from calligrax.data.recordings import read_demo, write_demo
from calligrax.errors import RecordingError

T, H, W = 5, 16, 16


def make_demo(char: str = "永", seed: int = 0, steps: int = T, **overrides) -> Demo:
    """A tiny random demonstration with awkward float32 values in it."""
    rng = np.random.default_rng(seed)
    quat_Tx4 = rng.normal(size=(steps, 4))
    quat_Tx4 /= np.linalg.norm(quat_Tx4, axis=1, keepdims=True)
    pose_Tx7 = np.concatenate([rng.normal(size=(steps, 3)) * 0.3, quat_Tx4], axis=1)
    pose_Tx7 = pose_Tx7.astype(np.float32)
    qpos_Tx7 = rng.uniform(-3, 3, size=(steps, 7)).astype(np.float32)
    # Values whose decimal text is long or special: must still read back bit-identical.
    pose_Tx7[0, :3] = [np.float32(0.1), np.float32(-0.0), np.float32(1e-40)]
    qpos_Tx7[0, :3] = [np.finfo(np.float32).max, np.finfo(np.float32).tiny, np.float32(1 / 3)]
    compression_T = rng.uniform(0, 0.003, size=steps).astype(np.float32)
    compression_T[0] = np.float32(1 / 3000)
    fields = dict(
        char=char,
        style_seed=seed,
        perturbation_seed=1000 + seed,
        lighting_scale=0.1 + seed,
        pose_scale=1 / 3,
        control_hz=20.0,
        pose_Tx7=pose_Tx7,
        image_TxHxWx3=rng.integers(0, 256, (steps, H, W, 3), dtype=np.uint8),
        qpos_Tx7=qpos_Tx7,
        compression_T=compression_T,
        # Not square, so a transposed canvas cannot pass.
        canvas_HxW=rng.integers(0, 256, (12, 10), dtype=np.uint8),
        version="test-1",
        extra={"expert": "scripted", "note": "ü"},
    )
    fields.update(overrides)
    return Demo(**fields)


def assert_same_demo(a: Demo, b: Demo) -> None:
    for field in dataclasses.fields(Demo):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, field.name
            assert x.tobytes() == y.tobytes(), field.name  # bit-identical, -0.0 included
        else:
            assert type(x) is type(y) and x == y, field.name


@pytest.fixture
def demo_file(tmp_path: Path) -> Path:
    return write_demo(demo_path(tmp_path, "永", 0), make_demo())


# ------------------------------------------------------------------------- round trip, format


def test_round_trip_is_bit_identical(tmp_path: Path) -> None:
    demo = make_demo(seed=3)
    path = write_demo(tmp_path / "a.mcap", demo)
    assert_same_demo(read_demo(path), demo)
    assert os.listdir(tmp_path) == ["a.mcap"]


def test_demo_path_naming() -> None:
    assert demo_path("data", "永", 0) == Path("data/06c38_000.mcap")
    assert demo_path("d", "a", 12) == Path("d/00061_012.mcap")
    assert demo_path("d", "永", 1234).name == "06c38_1234.mcap"
    with pytest.raises(RecordingError, match="one character"):
        demo_path("d", "永字", 0)
    with pytest.raises(RecordingError, match="index -1"):
        demo_path("d", "永", -1)


def test_file_layout_read_independently(demo_file: Path) -> None:
    """Checks the file with mcap's own reader and cv2, not with read_demo."""
    demo = make_demo()
    with open(demo_file, "rb") as f:
        reader = make_reader(f)
        messages: dict[str, list] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            assert json.loads(schema.data)["title"] == schema.name
            messages.setdefault(channel.topic, []).append((schema.name, message))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert {t: len(m) for t, m in messages.items()} == {
        "/pen/pose": T,
        "/camera/image": T,
        "/arm/joints": T,
        "/pen/compression": T,
        "/canvas": 1,
    }
    names = {t: {name for name, _ in m} for t, m in messages.items()}
    assert names == {
        "/pen/pose": {"foxglove.PoseInFrame"},
        "/camera/image": {"foxglove.CompressedImage"},
        "/arm/joints": {"calligrax.JointPositions"},
        "/pen/compression": {"calligrax.PenCompression"},
        "/canvas": {"foxglove.CompressedImage"},
    }
    # 20 Hz: t_k = k * 50 ms; the canvas at T / 20 Hz.
    for topic in ("/pen/pose", "/camera/image", "/arm/joints"):
        assert [m.log_time for _, m in messages[topic]] == [k * 50_000_000 for k in range(T)]
    assert messages["/canvas"][0][1].log_time == T * 50_000_000

    pose = json.loads(messages["/pen/pose"][2][1].data)
    assert pose["timestamp"] == {"sec": 0, "nsec": 100_000_000}
    assert pose["frame_id"] == "world"
    x, y, z, qw, qx, qy, qz = demo.pose_Tx7[2].tolist()
    assert pose["pose"]["position"] == {"x": x, "y": y, "z": z}
    assert pose["pose"]["orientation"] == {"x": qx, "y": qy, "z": qz, "w": qw}

    pressed = json.loads(messages["/pen/compression"][0][1].data)
    assert pressed["compression"] == float(np.float32(1 / 3000))
    # The spring force of that compression (250 N/m, the pen_slide joint), N.
    assert pressed["force"] == pytest.approx(250.0 / 3000, rel=1e-6)

    joints = json.loads(messages["/arm/joints"][4][1].data)
    assert joints["name"] == [f"joint{i}" for i in range(1, 8)]
    assert joints["position"] == demo.qpos_Tx7[4].tolist()

    image = json.loads(messages["/camera/image"][1][1].data)
    assert image["format"] == "png"
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(image["data"]), np.uint8), -1)
    # cv2 decodes to BGR: the PNG holds the true RGB colours.
    np.testing.assert_array_equal(bgr[..., ::-1], demo.image_TxHxWx3[1])
    canvas = json.loads(messages["/canvas"][0][1].data)
    grey = cv2.imdecode(np.frombuffer(base64.b64decode(canvas["data"]), np.uint8), -1)
    np.testing.assert_array_equal(grey, demo.canvas_HxW)

    assert metadata["calligrax"] == {
        "char": "永",
        "codepoint": "06c38",
        "style_seed": "0",
        "perturbation_seed": "1000",
        "lighting_scale": "0.1",
        "pose_scale": repr(1 / 3),
        "control_hz": "20.0",
        "steps": "5",
        "image_height": "16",
        "image_width": "16",
        "canvas_height": "12",
        "canvas_width": "10",
        "version": "test-1",
        "calligrax_version": calligrax.__version__,
    }
    assert metadata["calligrax.extra"] == {"expert": "scripted", "note": "ü"}


def test_the_expert_command_is_a_topic_when_the_demo_carries_one(tmp_path: Path) -> None:
    demo = make_demo()
    command_Tx7 = np.roll(demo.pose_Tx7, 1, axis=0)  # any unit-quaternion poses
    extra = {**demo.extra, "expert_pose_Tx7": json.dumps(command_Tx7.tolist())}
    demo = dataclasses.replace(demo, extra=extra)
    path = write_demo(tmp_path / "a.mcap", demo)
    with open(path, "rb") as f:
        found = list(make_reader(f).iter_messages(topics=["/expert/command"]))
    assert [s.name for s, _, _ in found] == ["foxglove.PoseInFrame"] * T
    assert [m.log_time for _, _, m in found] == [k * 50_000_000 for k in range(T)]
    x, y, z, qw, qx, qy, qz = command_Tx7[3].tolist()
    pose = json.loads(found[3][2].data)["pose"]
    assert pose == {"position": {"x": x, "y": y, "z": z},
                    "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}  # fmt: skip
    assert_same_demo(read_demo(path), demo)  # the reader takes the command from the metadata
    np.testing.assert_array_equal(data_demo.expert_command(read_demo(path)), command_Tx7)


def test_schemas_are_foxglove_json_schemas() -> None:
    pose = json.loads(data_schemas.POSE_IN_FRAME_SCHEMA_TEXT)
    assert pose["title"] == "foxglove.PoseInFrame"
    assert list(pose["properties"]) == ["timestamp", "frame_id", "pose"]
    assert pose["properties"]["timestamp"]["properties"]["nsec"]["maximum"] == 999_999_999
    inner = pose["properties"]["pose"]["properties"]
    assert list(inner["position"]["properties"]) == ["x", "y", "z"]
    assert list(inner["orientation"]["properties"]) == ["x", "y", "z", "w"]
    assert inner["orientation"]["title"] == "foxglove.Quaternion"
    image = json.loads(data_schemas.COMPRESSED_IMAGE_SCHEMA_TEXT)
    assert image["title"] == "foxglove.CompressedImage"
    assert list(image["properties"]) == ["timestamp", "frame_id", "data", "format"]
    assert image["properties"]["data"]["contentEncoding"] == "base64"
    joints = json.loads(data_schemas.JOINT_POSITIONS_SCHEMA_TEXT)
    assert list(joints["properties"]) == ["timestamp", "name", "position"]
    pressed = json.loads(data_schemas.PEN_COMPRESSION_SCHEMA_TEXT)
    assert pressed["title"] == "calligrax.PenCompression"
    assert list(pressed["properties"]) == ["timestamp", "compression", "force"]
    # Foxglove's generator writes 2-space indented JSON with a final newline.
    assert data_schemas.POSE_IN_FRAME_SCHEMA_TEXT.startswith('{\n  "title": "foxglove.PoseInFrame"')
    assert data_schemas.COMPRESSED_IMAGE_SCHEMA_TEXT.endswith("  }\n}\n")


def test_other_control_rate_times(tmp_path: Path) -> None:
    demo = make_demo(control_hz=30.0)
    path = write_demo(tmp_path / "a.mcap", demo)
    with open(path, "rb") as f:
        times = [m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/pen/pose"])]
    assert times == [0, 33_333_333, 66_666_667, 100_000_000, 133_333_333]
    assert read_demo(path).control_hz == 30.0


# ------------------------------------------------------------------ damaged files: byte level


def test_truncated_at_half_names_the_file(demo_file: Path) -> None:
    data = demo_file.read_bytes()
    demo_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match=rf"^{demo_file}: truncated"):
        read_demo(demo_file)


@pytest.mark.parametrize("cut", [0, 5, 8, 30, 200, 1000, -1, -8, -9, -40, -300])
def test_truncated_anywhere_is_a_recording_error(demo_file: Path, cut: int) -> None:
    data = demo_file.read_bytes()
    demo_file.write_bytes(data[:cut])
    with pytest.raises(RecordingError, match=str(demo_file)):
        read_demo(demo_file)


def test_corrupted_bytes_in_the_middle(demo_file: Path) -> None:
    data = bytearray(demo_file.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4] = bytes(b ^ 0xFF for b in data[middle : middle + 4])
    demo_file.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match=rf"^{demo_file}: corrupt"):
        read_demo(demo_file)


def test_any_flipped_byte_is_caught(demo_file: Path) -> None:
    """CRCs cover the whole file: flipping one bit anywhere is an error, never bad data."""
    data = demo_file.read_bytes()
    positions = range(0, len(data), max(1, len(data) // 150))
    for pos in [*positions, len(data) - 1, len(data) - 13]:
        damaged = bytearray(data)
        damaged[pos] ^= 0x10
        demo_file.write_bytes(bytes(damaged))
        with pytest.raises(RecordingError, match=str(demo_file)):
            read_demo(demo_file)


def test_wrong_magic(demo_file: Path) -> None:
    data = demo_file.read_bytes()
    demo_file.write_bytes(b"\x89PNG\r\n\x1a\n" + data[8:])
    with pytest.raises(RecordingError, match=rf"^{demo_file}: not an MCAP file"):
        read_demo(demo_file)


def test_not_mcap_and_missing(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(RecordingError, match="notes.mcap: not an MCAP file"):
        read_demo(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty.mcap: not an MCAP file"):
        read_demo(empty)
    with pytest.raises(RecordingError, match="nope.mcap: no such file"):
        read_demo(tmp_path / "nope.mcap")


# ------------------------------------------------------- damaged files: well-formed MCAP, bad data


def rebuild(src: Path, dst: Path, edit=None, metadata=None) -> Path:
    """Copies an MCAP file record by record with mcap's Writer, editing it on the way.

    Args:
      edit: `(topic, k, log_time, payload) -> None | (log_time, payload)`: None drops the
        message; payload is the decoded JSON object.
      metadata: `{name: dict}` -> `{name: dict}` applied to the metadata records.
    """
    schemas, channels, msgs, metas = {}, {}, [], {}
    with open(src, "rb") as f:
        for record in StreamReader(f).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                msgs.append(record)
            elif isinstance(record, Metadata):
                metas[record.name] = record.metadata
    with open(dst, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE)
        writer.start()
        for s in schemas.values():
            assert writer.register_schema(s.name, s.encoding, s.data) == s.id
        for c in channels.values():
            assert writer.register_channel(c.topic, c.message_encoding, c.schema_id) == c.id
        counts: dict[str, int] = {}
        for m in msgs:
            topic = channels[m.channel_id].topic
            k = counts[topic] = counts.get(topic, -1) + 1
            out = (m.log_time, json.loads(m.data))
            if edit is not None:
                out = edit(topic, k, *out)
            if out is not None:
                writer.add_message(m.channel_id, out[0], json.dumps(out[1]).encode(), out[0])
        for name, meta in (metadata(metas) if metadata else metas).items():
            writer.add_metadata(name, meta)
        writer.finish()
    return dst


def on(topic_k, change):
    """An `edit` that applies `change(log_time, payload)` to message (topic, k) only."""

    def edit(topic, k, log_time, payload):
        return change(log_time, payload) if (topic, k) == topic_k else (log_time, payload)

    return edit


def png_b64(image: np.ndarray) -> str:
    return base64.b64encode(cv2.imencode(".png", image)[1].tobytes()).decode()


def set_pose(path, value):
    def change(log_time, payload):
        node = payload["pose"]
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        return log_time, payload

    return change


def set_field(key, value):
    def change(log_time, payload):
        payload[key] = value
        return log_time, payload

    return change


BAD_FILES = {
    "missing_topic": (
        dict(edit=lambda topic, k, t, p: None if topic == "/arm/joints" else (t, p)),
        r"message counts disagree: /pen/pose 5, /camera/image 5, /arm/joints 0",
    ),
    "count_mismatch": (
        dict(edit=on(("/camera/image", 4), lambda t, p: None)),
        r"message counts disagree: .*/camera/image 4",
    ),
    "missing_metadata": (
        dict(metadata=lambda m: {k: v for k, v in m.items() if k != "calligrax"}),
        r"missing metadata record 'calligrax'; found \['calligrax.extra'\]",
    ),
    "missing_metadata_key": (
        dict(metadata=lambda m: {**m, "calligrax": {**m["calligrax"], "steps": "x"}}),
        r"metadata 'calligrax' steps='x': expected int",
    ),
    "metadata_steps_disagree": (
        dict(metadata=lambda m: {**m, "calligrax": {**m["calligrax"], "steps": "6"}}),
        r"message counts disagree",
    ),
    "time_not_increasing": (
        dict(edit=on(("/pen/pose", 2), lambda t, p: (50_000_000, p))),
        r"/pen/pose message 2: log time 50000000 ns is not after the previous",
    ),
    "time_not_k_over_hz": (
        dict(edit=on(("/arm/joints", 3), lambda t, p: (t + 1, p))),
        r"/arm/joints message 3: log time 150000001 ns, expected 150000000 ns",
    ),
    "json_timestamp_disagrees": (
        dict(edit=on(("/pen/pose", 1), set_field("timestamp", {"sec": 1, "nsec": 0}))),
        r"/pen/pose message 1: timestamp .* disagrees with log time 50000000 ns",
    ),
    "image_wrong_size": (
        dict(edit=on(("/camera/image", 1), set_field("data", png_b64(np.zeros((8, 8, 3), "u1"))))),
        r"/camera/image message 1: image \(8, 8, 3\) uint8, expected \(16, 16, 3\) uint8",
    ),
    "image_grey_on_camera": (
        dict(edit=on(("/camera/image", 0), set_field("data", png_b64(np.zeros((16, 16), "u1"))))),
        r"/camera/image message 0: image \(16, 16\) uint8, expected \(16, 16, 3\)",
    ),
    "image_with_alpha": (
        dict(
            edit=on(("/camera/image", 0), set_field("data", png_b64(np.zeros((16, 16, 4), "u1"))))
        ),
        r"/camera/image message 0: image \(16, 16, 4\) uint8, expected \(16, 16, 3\)",
    ),
    "image_16_bit": (
        dict(
            edit=on(("/camera/image", 0), set_field("data", png_b64(np.zeros((16, 16, 3), "u2"))))
        ),
        r"/camera/image message 0: image \(16, 16, 3\) uint16",
    ),
    "canvas_wrong_size": (
        dict(edit=on(("/canvas", 0), set_field("data", png_b64(np.zeros((10, 12), "u1"))))),
        r"/canvas message 0: image \(10, 12\) uint8, expected \(12, 10\) uint8",
    ),
    "image_does_not_decode": (
        dict(edit=on(("/camera/image", 2), set_field("data", base64.b64encode(b"xx").decode()))),
        r"/camera/image message 2: data does not decode as an image",
    ),
    "image_empty": (
        dict(edit=on(("/camera/image", 3), set_field("data", ""))),
        r"/camera/image message 3: data does not decode as an image",
    ),
    "image_data_not_a_string": (
        dict(edit=on(("/camera/image", 3), set_field("data", 7))),
        r"/camera/image message 3: data is not base64",
    ),
    "image_not_base64": (
        dict(edit=on(("/camera/image", 2), set_field("data", "!!!"))),
        r"/camera/image message 2: data is not base64",
    ),
    "image_format_jpeg": (
        dict(edit=on(("/camera/image", 2), set_field("format", "jpeg"))),
        r"/camera/image message 2: format 'jpeg', expected 'png'",
    ),
    "non_unit_quaternion": (
        dict(edit=on(("/pen/pose", 3), set_pose(["orientation", "w"], 0.5))),
        r"/pen/pose message 3: quaternion norm .*, expected 1 within 0.001",
    ),
    "nan_pose": (
        dict(edit=on(("/pen/pose", 1), set_pose(["position", "x"], float("nan")))),
        r"/pen/pose message 1 xx is nan: expected a finite number",
    ),
    "nan_joint": (
        dict(edit=on(("/arm/joints", 2), set_field("position", [float("nan")] * 7))),
        r"/arm/joints message 2 position\[0\] is nan",
    ),
    "not_float32": (
        dict(edit=on(("/pen/pose", 1), set_pose(["position", "y"], 0.1))),
        r"/pen/pose message 1 xy = 0.1 is not a float32 value",
    ),
    "string_number": (
        dict(edit=on(("/pen/pose", 1), set_pose(["position", "z"], "0.5"))),
        r"/pen/pose message 1 xz is '0.5': expected a number",
    ),
    "missing_field": (
        dict(edit=on(("/pen/pose", 4), lambda t, p: (t, {"timestamp": p["timestamp"]}))),
        r"/pen/pose message 4: missing field 'frame_id'",
    ),
    "joint_names": (
        dict(edit=on(("/arm/joints", 0), set_field("name", ["a"] * 7))),
        r"/arm/joints message 0: joint names",
    ),
}


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_content_is_named(demo_file: Path, tmp_path: Path, case: str) -> None:
    kwargs, message = BAD_FILES[case]
    bad = rebuild(demo_file, tmp_path / f"{case}.mcap", **kwargs)
    with pytest.raises(RecordingError, match=rf"^{re.escape(str(bad))}: {message}"):
        read_demo(bad)


def test_rebuild_without_edits_reads_back(demo_file: Path, tmp_path: Path) -> None:
    """The rebuild helper itself must not break files, else the cases above prove nothing."""
    assert_same_demo(read_demo(rebuild(demo_file, tmp_path / "copy.mcap")), make_demo())


def test_recording_from_before_the_sprung_pen_is_refused(demo_file: Path, tmp_path: Path) -> None:
    # A file as calligrax wrote them before the pen had its holder: no /pen/compression.
    old = tmp_path / "old.mcap"
    with open(demo_file, "rb") as f:
        records = list(StreamReader(f).records)
    with open(old, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE)
        writer.start()
        schema_ids, channel_ids = {}, {}
        for r in records:
            if isinstance(r, Schema) and r.name != "calligrax.PenCompression":
                schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
            elif (
                isinstance(r, Channel) and r.topic != "/pen/compression" and r.id not in channel_ids
            ):
                channel_ids[r.id] = writer.register_channel(
                    r.topic, r.message_encoding, schema_ids[r.schema_id]
                )
            elif isinstance(r, Message) and r.channel_id in channel_ids:
                writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time)
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, r.metadata)
        writer.finish()
    with pytest.raises(RecordingError) as err:
        read_demo(old)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{old}: no /pen/compression topic")
    assert "regenerate the demonstrations with python -m calligrax.demos --force" in message


def test_missing_channel(demo_file: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    with open(bad, "wb") as f:
        writer = Writer(f, compression=CompressionType.NONE)
        writer.start()
        writer.add_metadata("calligrax", {"steps": "1"})
        writer.finish()
    with pytest.raises(RecordingError, match=rf"^{bad}: missing topic /pen/pose; found none"):
        read_demo(bad)


# ------------------------------------------------------------------------ Demo validation


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (dict(pose_Tx7=np.zeros((T, 6), np.float32)), r"pose_Tx7 has shape \(5, 6\)"),
        (dict(pose_Tx7=np.zeros((T, 7))), r"pose_Tx7 has dtype float64: expected float32"),
        (dict(qpos_Tx7=np.zeros((T + 1, 7), np.float32)), r"qpos_Tx7 has shape \(6, 7\)"),
        (dict(compression_T=np.zeros((T, 1), np.float32)), r"compression_T has shape \(5, 1\)"),
        (dict(compression_T=np.full(T, np.nan, np.float32)), r"compression_T is not finite"),
        (dict(image_TxHxWx3=np.zeros((T, H, W), np.uint8)), r"image_TxHxWx3 has shape"),
        (dict(image_TxHxWx3=np.zeros((T, H, W, 3), np.float32)), r"dtype float32"),
        (dict(canvas_HxW=np.zeros((4, 4, 3), np.uint8)), r"canvas_HxW has shape"),
        (dict(canvas_HxW=[[0]]), r"canvas_HxW is a list"),
        (dict(char="ab"), r"Demo.char 'ab'"),
        (dict(style_seed=1.5), r"Demo.style_seed 1.5: expected an int"),
        (dict(control_hz=0.0), r"control_hz 0.0: expected > 0"),
        (dict(lighting_scale=float("nan")), r"lighting_scale nan"),
        (dict(version=""), r"Demo.version"),
        (dict(extra={"a": 1}), r"Demo.extra"),
    ],
)
def test_demo_validates(overrides: dict, message: str) -> None:
    with pytest.raises(RecordingError, match=message):
        make_demo(**overrides)


def test_demo_validates_values() -> None:
    pose_Tx7 = make_demo().pose_Tx7.copy()
    pose_Tx7[2, 3:] = [0.0, 0.6, 0.0, 0.802]  # |q| = 1.0014
    with pytest.raises(RecordingError, match=r"pose_Tx7\[2\] quaternion .* unit quaternion"):
        make_demo(pose_Tx7=pose_Tx7)
    pose_Tx7[2, 3:] = [0.0, 0.6, 0.0, 0.8005]  # |q| = 1.0004: within 1e-3
    make_demo(pose_Tx7=pose_Tx7)
    qpos_Tx7 = make_demo().qpos_Tx7.copy()
    qpos_Tx7[4, 6] = np.inf
    with pytest.raises(RecordingError, match=r"qpos_Tx7\[4\] is not finite"):
        make_demo(qpos_Tx7=qpos_Tx7)
    with pytest.raises(RecordingError, match="0 steps"):
        make_demo(
            pose_Tx7=np.zeros((0, 7), np.float32),
            qpos_Tx7=np.zeros((0, 7), np.float32),
            compression_T=np.zeros(0, np.float32),
            image_TxHxWx3=np.zeros((0, H, W, 3), np.uint8),
        )


# ------------------------------------------------------------------------ atomic writes


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    demo = make_demo()
    demo.pose_Tx7[3, 1] = np.nan  # arrays stay mutable: the writer fails at step 3
    path = demo_path(tmp_path, "永", 0)
    with pytest.raises(RecordingError, match="step 3: pose or qpos is not finite"):
        write_demo(path, demo)
    assert os.listdir(tmp_path) == []


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch) -> None:
    path = write_demo(tmp_path / "a.mcap", make_demo(seed=1))
    before = path.read_bytes()
    calls = []
    encode = cv2.imencode

    def flaky_imencode(ext, image):
        calls.append(ext)
        if len(calls) == 3:
            raise RuntimeError("disk on fire")
        return encode(ext, image)

    monkeypatch.setattr(cv2, "imencode", flaky_imencode)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_demo(path, make_demo(seed=2))
    assert len(calls) == 3
    assert os.listdir(tmp_path) == ["a.mcap"]
    assert path.read_bytes() == before


def test_write_rejects_non_demo(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="expected a Demo"):
        write_demo(tmp_path / "a.mcap", {"char": "永"})
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------ folders


def test_read_dir_sorted_and_filtered(tmp_path: Path) -> None:
    for char, index, seed in [("永", 1, 1), ("一", 0, 2), ("永", 0, 3)]:
        write_demo(demo_path(tmp_path, char, index), make_demo(char, seed))
    (tmp_path / "notes.txt").write_text("ignored: not *.mcap")
    demos = read_dir(tmp_path)
    # 一 is U+4E00, 永 U+6C38: file-name order.
    assert [(d.char, d.style_seed) for d in demos] == [("一", 2), ("永", 3), ("永", 1)]
    assert [d.style_seed for d in read_dir(tmp_path, characters="永")] == [3, 1]
    with pytest.raises(RecordingError, match=r"no demonstrations of 二 \(04e8c_\*.mcap\)"):
        read_dir(tmp_path, characters=["永", "二"])


def test_read_dir_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=rf"{tmp_path}/nope: no such directory .*\*.mcap"):
        read_dir(tmp_path / "nope")
    with pytest.raises(RecordingError, match=rf"no files match {tmp_path}/\*.mcap"):
        read_dir(tmp_path)
    write_demo(demo_path(tmp_path, "一", 0), make_demo("永"))
    with pytest.raises(RecordingError, match=r"04e00_000.mcap: holds '永' \(06c38\)"):
        read_dir(tmp_path)


def test_check_dir(tmp_path: Path) -> None:
    write_demo(demo_path(tmp_path, "永", 0), make_demo("永", 0))
    write_demo(demo_path(tmp_path, "一", 0), make_demo("一", 1, steps=3))
    lines = check_dir(tmp_path)
    assert len(lines) == 3
    assert lines[0].startswith("04e00_000.mcap  一 U+4E00  T=3 (0.15 s at 20 Hz)  image 16x16")
    assert lines[1].startswith("06c38_000.mcap  永 U+6C38  T=5")
    size = sum(p.stat().st_size for p in tmp_path.iterdir()) / 1024
    assert lines[2] == f"ok: 2 files, 2 characters (一永), 8 steps, {size:.1f} KiB"
    bad = demo_path(tmp_path, "永", 1)
    bad.write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(RecordingError, match=rf"^{bad}: truncated"):
        check_dir(tmp_path)


def test_writing_box_from_metadata_default_and_refused() -> None:
    assert data_demo.writing_box(make_demo()) == ((0.42, 0.0), 0.1)  # no keys: the default
    box = {"box_center_xy": "[0.4, -0.01]", "box_size_m": "0.08"}
    assert data_demo.writing_box(make_demo(extra=box)) == ((0.4, -0.01), 0.08)
    for bad in ({"box_size_m": "-0.1"}, {"box_center_xy": "[0.4]"}, {"box_center_xy": "x"}):
        with pytest.raises(RecordingError, match="not a box"):
            data_demo.writing_box(make_demo(extra=bad))
