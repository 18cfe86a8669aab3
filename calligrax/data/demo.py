"""One demonstration in memory, and what it says about the expert (its command, pen, box)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from calligrax.errors import ConfigError, RecordingError
from calligrax.task import glyphs

QUAT_NORM_TOL = 1e-3
DEMO_NAME_RE = re.compile(r"^([0-9a-f]{5,6})_(\d{3,})\.mcap$")


@dataclasses.dataclass(frozen=True, eq=False)
class Demo:
    """One scripted-expert demonstration of one character.

    Attributes:
      char: the character written, one code point (e.g. "永").
      style_seed: seed of the stroke-style sampling.
      perturbation_seed: seed of the trajectory perturbations.
      lighting_scale: scene lighting multiplier (1 = nominal).
      pose_scale: writing-box size multiplier (1 = nominal).
      control_hz: control rate [Hz]; step k is at t_k = k / control_hz [s].
      pose_Tx7: float32 pen pose per step: pen_tip position xyz [m] in the world frame, then its
        unit quaternion (w, x, y, z).
      image_TxHxWx3: uint8 RGB camera frame per step.
      qpos_Tx7: float32 xArm7 joint angles per step [rad].
      compression_T: float32 compression of the pen in its sprung holder per step [m].
      canvas_HxW: uint8 final written canvas, 255 = white paper, 0 = ink; row 0 is the
        character's top, column 0 its left (the writing-box PNG convention).
      version: calligrax version that made the demonstration.
      extra: free-form string annotations (e.g. expert settings).

    Construction checks shapes, dtypes, finiteness and unit quaternions (RecordingError).
    Instances compare by identity (eq=False): they hold arrays.
    """

    char: str
    style_seed: int
    perturbation_seed: int
    lighting_scale: float
    pose_scale: float
    control_hz: float
    pose_Tx7: np.ndarray
    image_TxHxWx3: np.ndarray
    qpos_Tx7: np.ndarray
    compression_T: np.ndarray
    canvas_HxW: np.ndarray
    version: str
    extra: dict[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.char, str) or len(self.char) != 1:
            raise RecordingError(f"Demo.char {self.char!r}: expected exactly one character")
        for name in ("style_seed", "perturbation_seed"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or isinstance(value, bool):
                raise RecordingError(f"Demo.{name} {value!r}: expected an int")
        for name in ("lighting_scale", "pose_scale", "control_hz"):
            value = getattr(self, name)
            if not isinstance(value, int | float | np.floating) or not math.isfinite(value):
                raise RecordingError(f"Demo.{name} {value!r}: expected a finite float")
        if self.control_hz <= 0:
            raise RecordingError(f"Demo.control_hz {self.control_hz!r}: expected > 0 Hz")
        if not isinstance(self.version, str) or not self.version:
            raise RecordingError(f"Demo.version {self.version!r}: expected a non-empty string")
        if not isinstance(self.extra, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.extra.items()
        ):
            raise RecordingError(f"Demo.extra {self.extra!r}: expected a dict[str, str]")

        _check_array("pose_Tx7", self.pose_Tx7, np.float32, (None, 7))
        t = self.pose_Tx7.shape[0]
        if t < 1:
            raise RecordingError("Demo.pose_Tx7 has 0 steps: expected T >= 1")
        _check_array("qpos_Tx7", self.qpos_Tx7, np.float32, (t, 7))
        _check_array("compression_T", self.compression_T, np.float32, (t,))
        if not np.isfinite(self.compression_T).all():
            raise RecordingError("Demo.compression_T is not finite (NaN or inf)")
        _check_array("image_TxHxWx3", self.image_TxHxWx3, np.uint8, (t, None, None, 3))
        _check_array("canvas_HxW", self.canvas_HxW, np.uint8, (None, None))
        if 0 in self.image_TxHxWx3.shape[1:3] or 0 in self.canvas_HxW.shape:
            raise RecordingError(
                f"Demo image {self.image_TxHxWx3.shape} / canvas {self.canvas_HxW.shape}:"
                " expected non-empty images"
            )
        for name in ("pose_Tx7", "qpos_Tx7"):
            bad = np.flatnonzero(~np.isfinite(getattr(self, name)).all(axis=1))
            if bad.size:
                raise RecordingError(f"Demo.{name}[{bad[0]}] is not finite (NaN or inf)")
        norm_T = np.linalg.norm(self.pose_Tx7[:, 3:].astype(np.float64), axis=1)
        bad = np.flatnonzero(np.abs(norm_T - 1.0) > QUAT_NORM_TOL)
        if bad.size:
            k = int(bad[0])
            raise RecordingError(
                f"Demo.pose_Tx7[{k}] quaternion {self.pose_Tx7[k, 3:].tolist()} has norm"
                f" {norm_T[k]:.6f}: expected a unit quaternion (|q| - 1 within {QUAT_NORM_TOL})"
            )

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return int(self.pose_Tx7.shape[0])

    @property
    def image_hw(self) -> tuple[int, int]:
        """Camera image (height, width) [px]."""
        return int(self.image_TxHxWx3.shape[1]), int(self.image_TxHxWx3.shape[2])


def _check_array(name: str, array: Any, dtype: type, shape: tuple[int | None, ...]) -> None:
    pattern = "(" + ", ".join("*" if d is None else str(d) for d in shape) + ")"
    if not isinstance(array, np.ndarray):
        raise RecordingError(
            f"Demo.{name} is a {type(array).__name__}: expected an np.ndarray {pattern}"
        )
    if array.dtype != dtype:
        raise RecordingError(
            f"Demo.{name} has dtype {array.dtype}: expected {np.dtype(dtype)}"
            f" (cast with .astype(np.{np.dtype(dtype)}))"
        )
    if array.ndim != len(shape) or any(
        d is not None and n != d for n, d in zip(array.shape, shape, strict=True)
    ):
        raise RecordingError(f"Demo.{name} has shape {array.shape}: expected {pattern}")


def step_time_ns(k: int, control_hz: float) -> int:
    """Log time of control step k: t_k = k / control_hz, in integer nanoseconds."""
    return round(k * 1e9 / control_hz)


def demo_path(out_dir: str | os.PathLike, char: str, index: int) -> Path:
    """The file of demonstration `index` of `char`: `<5-hex-digit codepoint>_<index:03d>.mcap`.

    For example `demo_path("data", "永", 0) == Path("data/06c38_000.mcap")`.
    """
    if not isinstance(char, str) or len(char) != 1:
        raise RecordingError(f"demo_path char {char!r}: expected exactly one character")
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or index < 0:
        raise RecordingError(f"demo_path index {index!r}: expected an int >= 0")
    return Path(out_dir) / f"{ord(char):05x}_{int(index):03d}.mcap"


def writing_box(demo: Demo) -> tuple[tuple[float, float], float]:
    """((cx, cy), size) of the writing box the demonstration wrote in, world m.

    From the metadata keys "box_center_xy" (JSON) and "box_size_m"; the default box
    (`glyphs.WritingBox()`: (0.42, 0), 0.1 m) when they are absent.

    Raises:
      RecordingError: a key is there but is not a finite centre or a positive size.
    """
    default = glyphs.WritingBox()
    try:
        center = json.loads(demo.extra.get("box_center_xy", json.dumps(default.center_xy)))
        box = glyphs.WritingBox(center, float(demo.extra.get("box_size_m", default.size)))
    except (ValueError, TypeError, ConfigError) as e:
        raise RecordingError(f"metadata box_center_xy/box_size_m is not a box: {e}") from None
    return box.center_xy, box.size


def expert_command(demo: Demo) -> np.ndarray:
    """The expert's commanded pen pose per step, (T, 7) float32: the action of imitation.

    `pose_Tx7` is what the pen did; the command is what the expert asked for. At control
    step k the expert commands pose k + 1 and the servo reaches only about 80 % of that step
    by the next frame (the tracking lag), so a policy trained to predict the *measured* next
    pose and then commanding it moves at about 80 % of the expert's speed and never presses.
    The demonstrations keep the command in the metadata key "expert_pose_Tx7" (JSON).

    Raises:
      RecordingError: the key is missing or is not T finite poses with unit quaternions.
    """
    text = demo.extra.get("expert_pose_Tx7")
    if text is None:
        raise RecordingError(
            f"demonstration of {demo.char!r} (style seed {demo.style_seed}) has no expert "
            "command (metadata 'expert_pose_Tx7'): regenerate it with python -m calligrax.demos"
            " --force"
        )
    try:
        command = np.asarray(json.loads(text), np.float64)
    except (ValueError, TypeError) as e:
        raise RecordingError(f"metadata 'expert_pose_Tx7' is not a JSON array: {e}") from None
    ok = command.shape == (demo.steps, 7) and bool(np.isfinite(command).all())
    if ok:
        ok = bool(np.all(np.abs(np.linalg.norm(command[:, 3:], axis=1) - 1) <= QUAT_NORM_TOL))
    if not ok:
        raise RecordingError(
            f"metadata 'expert_pose_Tx7' has shape {command.shape}: expected ({demo.steps}, 7)"
            " finite poses with unit quaternions"
        )
    return command.astype(np.float32)


def expert_pen_down(demo: Demo) -> np.ndarray:
    """The expert's commanded pen-down flag per step, (T,) bool (metadata "expert_pen_down_T").

    Raises:
      RecordingError: the key is missing or is not T characters of "0" and "1".
    """
    text = demo.extra.get("expert_pen_down_T")
    if text is None:
        raise RecordingError(
            f"demonstration of {demo.char!r} (style seed {demo.style_seed}) has no expert "
            "pen-down flags (metadata 'expert_pen_down_T'): regenerate it with python -m "
            "calligrax.demos --force, or train with model.pen_head=false"
        )
    return _flags(demo, "expert_pen_down_T", text)


def clock_pen_down(demo: Demo) -> np.ndarray:
    """The pen flag the stroke clock counts per step, (T,) bool: in a DAgger recording the
    policy's own press decisions (metadata "clock_pen_down_T"; the clock as the policy held it
    online), else the expert's (`expert_pen_down`)."""
    text = demo.extra.get("clock_pen_down_T")
    return expert_pen_down(demo) if text is None else _flags(demo, "clock_pen_down_T", text)


def flags_text(flags_T) -> str:
    """Per-step bool flags as the metadata string `expert_pen_down` and `clock_pen_down` read
    ("0" and "1" per step)."""
    return "".join("1" if f else "0" for f in flags_T)


def _flags(demo: Demo, key: str, text: str) -> np.ndarray:
    if len(text) != demo.steps or set(text) - {"0", "1"}:
        raise RecordingError(
            f"metadata '{key}' has {len(text)} characters: expected {demo.steps}"
            " characters, each 0 or 1"
        )
    return np.frombuffer(text.encode(), np.uint8) == ord("1")
