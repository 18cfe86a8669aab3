"""Demonstrations as MCAP files that open in Foxglove, and their strict reader.

One demonstration is one MCAP file holding, per control step k (log time t_k = k / control_hz,
starting at 0):

  `/pen/pose`     foxglove.PoseInFrame      pen_tip site pose in frame "world"
  `/camera/image` foxglove.CompressedImage  RGB camera frame as PNG
  `/arm/joints`   calligrax.JointPositions  the 7 xArm7 joint angles [rad]
  `/pen/compression` calligrax.PenCompression  the pen's compression in its sprung holder [m]
                  and the spring force [N] (Foxglove plots both in its Plot panel)

plus one `/canvas` foxglove.CompressedImage (8-bit grey PNG of the final written canvas) at
t_T = T / control_hz, and a metadata record "calligrax" with every scalar of the `Demo`. A
demonstration that carries the expert's command (metadata "expert_pose_Tx7") also has it per
step on `/expert/command` (foxglove.PoseInFrame) for Foxglove to plot beside `/pen/pose`
(`docs/foxglove-layout.json`); the reader takes the command from the metadata and ignores it.
Schemas are JSON Schema ("jsonschema"), messages JSON ("json"): Foxglove's well-known schemas,
so Foxglove shows the pose in 3D and the images in its Image panel.

Files are written uncompressed (PNG is already compressed, and the mcap package needs the
optional zstandard/lz4 modules for chunk compression) with every CRC the format has: chunk,
data-section and summary. `read_demo` checks all of them, so a truncated file or one with a
flipped byte anywhere is reported as a `RecordingError`, never a stray exception or bad data.
A recording without `/pen/compression` (made before the pen had its sprung holder) is refused
with a message that says to regenerate it.

Poses and joint angles are float32 in memory and float64 numbers in JSON; every float32 is
exactly a float64 and Python prints floats in the shortest form that reads back the same, so
they read back bit-identical. The reader rejects numbers that are not float32 values.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import math
import os
import struct
import zlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

import calligrax
from calligrax.data.demo import QUAT_NORM_TOL, Demo, expert_command, step_time_ns
from calligrax.data.schemas import (
    CAMERA_FRAME,
    CANVAS_FRAME,
    COMMAND_SCHEMA,
    EXTRA_METADATA_NAME,
    JOINT_NAMES,
    METADATA_NAME,
    STEP_TOPICS,
    TOPIC_CANVAS,
    TOPIC_COMMAND,
    TOPIC_COMPRESSION,
    TOPIC_IMAGE,
    TOPIC_JOINTS,
    TOPIC_POSE,
    TOPIC_SCHEMAS,
    WORLD_FRAME,
)
from calligrax.errors import RecordingError
from calligrax.io import write_atomic
from calligrax.world.scene import PEN_STIFFNESS

_MAGIC = b"\x89MCAP0\r\n"
# Footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + crc (4).
_FOOTER_RECORD_LEN = 1 + 8 + 8 + 8 + 4


# --------------------------------------------------------------------------------------- write


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _png(image: np.ndarray, what: str) -> str:
    """PNG bytes of a uint8 RGB (HxWx3) or grey (HxW) image, base64 for the JSON message."""
    # cv2 writes its input as BGR; flip so the PNG holds the true RGB colours.
    bgr = image[..., ::-1] if image.ndim == 3 else image
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr))
    if not ok:
        raise RecordingError(f"cv2.imencode could not encode {what} {image.shape} as PNG")
    return base64.b64encode(buf.tobytes()).decode("ascii")


def _json(message: dict[str, Any]) -> bytes:
    # allow_nan=False: NaN is not JSON; a demo mutated after construction must not slip through.
    return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()


def _metadata(demo: Demo) -> dict[str, str]:
    h, w = demo.image_hw
    return {
        "char": demo.char,
        "codepoint": f"{ord(demo.char):05x}",
        "style_seed": str(int(demo.style_seed)),
        "perturbation_seed": str(int(demo.perturbation_seed)),
        # repr of a float is the shortest text that reads back to the same float.
        "lighting_scale": repr(float(demo.lighting_scale)),
        "pose_scale": repr(float(demo.pose_scale)),
        "control_hz": repr(float(demo.control_hz)),
        "steps": str(demo.steps),
        "image_height": str(h),
        "image_width": str(w),
        "canvas_height": str(demo.canvas_HxW.shape[0]),
        "canvas_width": str(demo.canvas_HxW.shape[1]),
        "version": demo.version,
        "calligrax_version": calligrax.__version__,
    }


def _pose_in_world(pose_7: np.ndarray) -> dict[str, Any]:
    """A foxglove.PoseInFrame payload (without its timestamp) of a pen pose (xyz, wxyz)."""
    x, y, z, qw, qx, qy, qz = (float(v) for v in pose_7)
    return {
        "frame_id": WORLD_FRAME,
        "pose": {
            "position": {"x": x, "y": y, "z": z},
            "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
        },
    }


def _write_stream(stream: Any, demo: Demo) -> None:
    writer = Writer(stream, compression=CompressionType.NONE, enable_data_crcs=True)
    writer.start(profile="", library=f"calligrax {calligrax.__version__}")
    command_Tx7 = expert_command(demo) if "expert_pose_Tx7" in demo.extra else None
    topics = dict(TOPIC_SCHEMAS)
    if command_Tx7 is not None:
        topics[TOPIC_COMMAND] = COMMAND_SCHEMA
    schema_ids: dict[str, int] = {}
    channel_ids: dict[str, int] = {}
    for topic, (schema_name, text) in topics.items():
        if schema_name not in schema_ids:
            schema_ids[schema_name] = writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=text.encode()
            )
        channel_ids[topic] = writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_ids[schema_name]
        )

    def add(topic: str, sequence: int, t_ns: int, payload: dict[str, Any]) -> None:
        data = _json({"timestamp": _stamp(t_ns), **payload})
        writer.add_message(channel_ids[topic], t_ns, data, t_ns, sequence)

    for k in range(demo.steps):
        t_ns = step_time_ns(k, demo.control_hz)
        pose = demo.pose_Tx7[k]
        qpos = demo.qpos_Tx7[k]
        # The arrays are mutable, so recheck what the constructor checked before writing.
        if not (np.isfinite(pose).all() and np.isfinite(qpos).all()):
            raise RecordingError(f"Demo step {k}: pose or qpos is not finite (NaN or inf)")
        add(TOPIC_POSE, k, t_ns, _pose_in_world(pose))
        if command_Tx7 is not None:
            add(TOPIC_COMMAND, k, t_ns, _pose_in_world(command_Tx7[k]))
        add(
            TOPIC_IMAGE,
            k,
            t_ns,
            {
                "frame_id": CAMERA_FRAME,
                "data": _png(demo.image_TxHxWx3[k], f"camera frame {k}"),
                "format": "png",
            },
        )
        add(
            TOPIC_JOINTS,
            k,
            t_ns,
            {"name": list(JOINT_NAMES), "position": [float(v) for v in qpos]},
        )
        compression = float(demo.compression_T[k])
        if not math.isfinite(compression):
            raise RecordingError(f"Demo step {k}: compression is not finite (NaN or inf)")
        force = float(np.float32(PEN_STIFFNESS * compression))
        add(TOPIC_COMPRESSION, k, t_ns, {"compression": compression, "force": force})
    add(
        TOPIC_CANVAS,
        0,
        step_time_ns(demo.steps, demo.control_hz),
        {"frame_id": CANVAS_FRAME, "data": _png(demo.canvas_HxW, "canvas"), "format": "png"},
    )
    writer.add_metadata(METADATA_NAME, _metadata(demo))
    writer.add_metadata(EXTRA_METADATA_NAME, dict(demo.extra))
    writer.finish()


def write_demo(path: str | os.PathLike, demo: Demo) -> Path:
    """Writes `demo` to the MCAP file `path`, atomically.

    The file is written to a temporary file in the same directory and renamed over `path` only
    once complete, so `path` is never left half-written (an existing file stays as it was if
    writing fails). Missing parent directories are created.

    Returns:
      `path` as a Path.
    """
    path = Path(path)
    if not isinstance(demo, Demo):
        raise RecordingError(f"write_demo {path}: expected a Demo, got {type(demo).__name__}")
    return write_atomic(path, lambda f: _write_stream(f, demo), fsync=True)


# ---------------------------------------------------------------------------------------- read


def _check_integrity(data: bytes) -> None:
    """Raises RecordingError unless `data` has MCAP magic at both ends and a valid summary CRC.

    The data-section and chunk CRCs are checked while streaming the records.
    """
    if data[: len(_MAGIC)] != _MAGIC:
        raise RecordingError(
            f"not an MCAP file: starts with {data[:8]!r}, expected the MCAP magic {_MAGIC!r}"
        )
    if len(data) < 2 * len(_MAGIC) + _FOOTER_RECORD_LEN or data[-len(_MAGIC) :] != _MAGIC:
        raise RecordingError(
            f"truncated MCAP file ({len(data)} bytes): no MCAP magic at the end"
            " (cut short, or still being written)"
        )
    footer = len(data) - len(_MAGIC) - _FOOTER_RECORD_LEN
    opcode, length, summary_start, _, summary_crc = struct.unpack_from("<BQQQI", data, footer)
    if opcode != 0x02 or length != _FOOTER_RECORD_LEN - 9:
        raise RecordingError("corrupt MCAP file: no footer record before the end magic")
    crc_start = summary_start if summary_start else footer
    if not 0 < crc_start <= footer:
        raise RecordingError(f"corrupt MCAP file: footer summary_start {summary_start} is invalid")
    if summary_crc and zlib.crc32(data[crc_start : len(data) - len(_MAGIC) - 4]) != summary_crc:
        raise RecordingError("corrupt MCAP file: summary section CRC mismatch")


def _records(data: bytes) -> list[Any]:
    # Data-section CRC + chunk CRCs cover every byte before the summary (which
    # `_check_integrity` covers). mcap raises many exception types on malformed input.
    try:
        _check_integrity(data)
        reader = StreamReader(io.BytesIO(data), validate_crcs=True, record_size_limit=len(data))
        return list(reader.records)
    except RecordingError:
        raise
    except (
        McapError,
        ValueError,
        struct.error,
        EOFError,
        KeyError,
        IndexError,
        OverflowError,
        MemoryError,
        UnicodeDecodeError,
    ) as err:
        raise RecordingError(f"corrupt MCAP file ({type(err).__name__}: {err})") from None


def _number(value: Any, where: str, float32: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise RecordingError(f"{where} is {value!r}: expected a number")
    value = float(value)
    if not math.isfinite(value):
        raise RecordingError(f"{where} is {value}: expected a finite number (NaN or inf found)")
    if float32 and float(np.float32(value)) != value:
        raise RecordingError(
            f"{where} = {value!r} is not a float32 value (calligrax stores float32 exactly)"
        )
    return value


def _field(obj: Any, key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise RecordingError(f"{where}: missing field {key!r}")
    return obj[key]


def _decode_png(message: dict[str, Any], where: str, shape: tuple[int, ...]) -> np.ndarray:
    if _field(message, "format", where) != "png":
        raise RecordingError(f"{where}: format {message['format']!r}, expected 'png'")
    try:
        raw = base64.b64decode(_field(message, "data", where), validate=True)
    except (binascii.Error, TypeError, ValueError) as err:
        raise RecordingError(f"{where}: data is not base64 ({err})") from None
    try:
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED) if raw else None
    except cv2.error:
        image = None
    if image is None:
        raise RecordingError(f"{where}: data does not decode as an image")
    if image.dtype != np.uint8 or image.shape != shape:
        raise RecordingError(
            f"{where}: image {image.shape} {image.dtype}, expected {shape} uint8"
            f" ({'RGB' if len(shape) == 3 else 'grey'} 8-bit)"
        )
    return image[..., ::-1] if image.ndim == 3 else image


def _meta_value(meta: dict[str, str], key: str, kind: type) -> Any:
    if key not in meta:
        raise RecordingError(f"metadata {METADATA_NAME!r} has no key {key!r}")
    try:
        value = kind(meta[key])
    except ValueError:
        raise RecordingError(
            f"metadata {METADATA_NAME!r} {key}={meta[key]!r}: expected {kind.__name__}"
        ) from None
    if kind is int and value < 0 and key not in ("style_seed", "perturbation_seed"):
        raise RecordingError(f"metadata {METADATA_NAME!r} {key}={value}: expected >= 0")
    return value


def _collect(
    data: bytes,
) -> tuple[dict[str, tuple[Channel, Schema | None]], dict[str, list[Message]], dict[str, dict]]:
    """Reads the records of an MCAP file: {topic: (channel, schema)}, {topic: messages in file
    order}, {metadata name: metadata}."""
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    messages: dict[str, list[Message]] = {}
    metadata: dict[str, dict[str, str]] = {}
    for record in _records(data):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.id in channels:
                continue  # repeated in the summary section
            if any(c.topic == record.topic for c in channels.values()):
                raise RecordingError(f"two channels for topic {record.topic}")
            channels[record.id] = record
            messages[record.topic] = []
        elif isinstance(record, Message):
            if record.channel_id not in channels:
                raise RecordingError(f"message on unknown channel id {record.channel_id}")
            messages[channels[record.channel_id].topic].append(record)
        elif isinstance(record, Metadata):
            metadata[record.name] = record.metadata
    topics = {c.topic: (c, schemas.get(c.schema_id)) for c in channels.values()}
    return topics, messages, metadata


def _parse(data: bytes) -> Demo:
    """Parses and checks one MCAP file's bytes; errors do not name the file yet."""
    topics, messages, metadata = _collect(data)
    if TOPIC_COMPRESSION not in topics and TOPIC_POSE in topics:
        raise RecordingError(
            f"no {TOPIC_COMPRESSION} topic: a recording from before the sprung pen holder; "
            "regenerate the demonstrations with python -m calligrax.demos --force"
        )
    for topic, (schema_name, _) in TOPIC_SCHEMAS.items():
        if topic not in topics:
            raise RecordingError(f"missing topic {topic}; found {sorted(topics) or 'none'}")
        channel, schema = topics[topic]
        if channel.message_encoding != MessageEncoding.JSON:
            raise RecordingError(
                f"{topic}: message encoding {channel.message_encoding!r}, expected 'json'"
            )
        if schema is None or (schema.name, schema.encoding) != (
            schema_name,
            SchemaEncoding.JSONSchema,
        ):
            found = None if schema is None else (schema.name, schema.encoding)
            raise RecordingError(
                f"{topic}: schema {found}, expected ({schema_name!r}, 'jsonschema')"
            )
    if METADATA_NAME not in metadata:
        raise RecordingError(
            f"missing metadata record {METADATA_NAME!r}; found {sorted(metadata) or 'none'}"
        )
    meta = metadata[METADATA_NAME]
    steps = _meta_value(meta, "steps", int)
    control_hz = _meta_value(meta, "control_hz", float)
    if not (math.isfinite(control_hz) and control_hz > 0):
        raise RecordingError(f"metadata control_hz={control_hz}: expected a finite rate > 0 Hz")
    image_shape = (
        _meta_value(meta, "image_height", int),
        _meta_value(meta, "image_width", int),
        3,
    )
    canvas_shape = (_meta_value(meta, "canvas_height", int), _meta_value(meta, "canvas_width", int))

    counts = {topic: len(messages[topic]) for topic in (*STEP_TOPICS, TOPIC_CANVAS)}
    expected = {**dict.fromkeys(STEP_TOPICS, steps), TOPIC_CANVAS: 1}
    if counts != expected:
        found = ", ".join(f"{t} {n}" for t, n in counts.items())
        raise RecordingError(
            f"message counts disagree: {found}; expected {steps} per step topic"
            f" (metadata steps) and 1 on {TOPIC_CANVAS}"
        )

    def decoded(topic: str) -> list[tuple[str, dict[str, Any]]]:
        """JSON payloads of `topic` in file order, after checking their times."""
        out = []
        for k, message in enumerate(messages[topic]):
            where = f"{topic} message {k}"
            t_ns = step_time_ns(steps if topic == TOPIC_CANVAS else k, control_hz)
            if k > 0 and message.log_time <= messages[topic][k - 1].log_time:
                raise RecordingError(
                    f"{where}: log time {message.log_time} ns is not after the previous"
                    f" {messages[topic][k - 1].log_time} ns (timestamps must strictly increase)"
                )
            if message.log_time != t_ns:
                raise RecordingError(
                    f"{where}: log time {message.log_time} ns, expected {t_ns} ns"
                    f" (k / control_hz with control_hz = {control_hz} Hz)"
                )
            try:
                payload = json.loads(message.data)
            except (UnicodeDecodeError, ValueError) as err:
                raise RecordingError(f"{where}: not JSON ({err})") from None
            if not isinstance(payload, dict):
                raise RecordingError(f"{where}: expected a JSON object")
            if _field(payload, "timestamp", where) != _stamp(t_ns):
                raise RecordingError(
                    f"{where}: timestamp {payload['timestamp']} disagrees with log time {t_ns} ns"
                )
            out.append((where, payload))
        return out

    pose_Tx7 = np.empty((steps, 7), np.float32)
    for k, (where, m) in enumerate(decoded(TOPIC_POSE)):
        if _field(m, "frame_id", where) != WORLD_FRAME:
            raise RecordingError(f"{where}: frame_id {m['frame_id']!r}, expected 'world'")
        pose = _field(m, "pose", where)
        position = _field(pose, "position", where + " pose")
        orientation = _field(pose, "orientation", where + " pose")
        pose_Tx7[k, :3] = [_number(_field(position, a, where), f"{where} x{a}") for a in "xyz"]
        pose_Tx7[k, 3:] = [_number(_field(orientation, a, where), f"{where} q{a}") for a in "wxyz"]
        norm = float(np.linalg.norm(pose_Tx7[k, 3:].astype(np.float64)))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise RecordingError(
                f"{where}: quaternion norm {norm:.6f}, expected 1 within {QUAT_NORM_TOL}"
            )

    qpos_Tx7 = np.empty((steps, 7), np.float32)
    for k, (where, m) in enumerate(decoded(TOPIC_JOINTS)):
        names = _field(m, "name", where)
        if names != list(JOINT_NAMES):
            raise RecordingError(f"{where}: joint names {names!r}, expected {list(JOINT_NAMES)}")
        position = _field(m, "position", where)
        if not isinstance(position, list) or len(position) != 7:
            raise RecordingError(f"{where}: position {position!r}, expected 7 joint angles")
        qpos_Tx7[k] = [_number(v, f"{where} position[{i}]") for i, v in enumerate(position)]

    compression_T = np.empty(steps, np.float32)
    for k, (where, m) in enumerate(decoded(TOPIC_COMPRESSION)):
        compression_T[k] = _number(_field(m, "compression", where), f"{where} compression")

    image_TxHxWx3 = np.empty((steps, *image_shape), np.uint8)
    for k, (where, m) in enumerate(decoded(TOPIC_IMAGE)):
        image_TxHxWx3[k] = _decode_png(m, where, image_shape)
    ((where, m),) = decoded(TOPIC_CANVAS)
    canvas_HxW = _decode_png(m, where, canvas_shape)

    char = meta.get("char", "")
    if meta.get("codepoint") != (f"{ord(char):05x}" if len(char) == 1 else None):
        raise RecordingError(
            f"metadata char {char!r} and codepoint {meta.get('codepoint')!r} disagree"
        )
    return Demo(
        char=char,
        style_seed=_meta_value(meta, "style_seed", int),
        perturbation_seed=_meta_value(meta, "perturbation_seed", int),
        lighting_scale=_meta_value(meta, "lighting_scale", float),
        pose_scale=_meta_value(meta, "pose_scale", float),
        control_hz=control_hz,
        pose_Tx7=pose_Tx7,
        image_TxHxWx3=image_TxHxWx3,
        qpos_Tx7=qpos_Tx7,
        compression_T=compression_T,
        canvas_HxW=canvas_HxW,
        version=_meta_value(meta, "version", str),
        extra=dict(metadata.get(EXTRA_METADATA_NAME, {})),
    )


def read_demo(path: str | os.PathLike) -> Demo:
    """Reads and checks one demonstration file.

    Raises:
      RecordingError: naming the file and the problem, for a missing file, a file that is not
        MCAP, truncated or corrupted (any CRC mismatch), a missing topic or metadata, message
        counts that disagree, timestamps that are not strictly increasing or not k / control_hz,
        images of the wrong size/channels or that do not decode, non-unit quaternions
        (| |q| - 1 | > 1e-3), NaNs, or numbers that are not float32 values.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except OSError as err:
        raise RecordingError(f"{path}: cannot read ({err.strerror or err})") from None
    try:
        return _parse(data)
    except RecordingError as err:
        raise RecordingError(f"{path}: {err}") from None
