"""Training the policy on the expert demonstrations: one jitted step, checkpoints, exact resume.

    python -m calligrax.train [--config NAME ...] [--steps N] [--out DIR] [--resume DIR]
                              [--overwrite] [--set model.latent_dim=32 ...] [field=value ...]

Config is typed frozen dataclasses (`TrainConfig` and its sections) with the CPU default in
code. A named config `experiments/configs/NAME.json` holds overrides on top of it (`default`:
none, the CPU run of `make train`; `full`: the GPU size; `ablation_*`: the paper's ablations);
several `--config` apply in order (`--config full --config ablation_no_vae` is the ablation at
GPU size). On a GPU without `--config`, `full` is used. `--set field=value` (or a bare
`field=value`) sets any field, the value parsed with the field's type.

Data: every frame of the demonstrations stays on the device as uint8, with its normalized pose
and time. A training sample is (demonstration, step t) for t in [0, T-2]: the window of frames
max(start, t-W+1) .. t (the start padded by repeating frame 0, as `calligrax.model` says), and
the targets of frame t+1. Demonstrations are split by index: per character, the first
`val_per_character` are validation, the rest training.

One `jax.jit` (state donated) covers sampling the batch, gathering it on the device,
augmentation, the loss and its gradient, and the optax update: `train_step(state, key)`. The
per-step key is `fold_in(key, step)`, so a run resumed from a checkpoint (params, optimizer
state, step, key) continues bit for bit. Metrics are fetched one step late so the host never
waits for the device; a non-finite loss term or gradient raises `TrainingDivergedError` before
anything of that state is saved.

A run folder `runs/<name>-<YYYYmmdd-HHMMSS>/` (or `--out`) gets config.json at the start,
metrics.jsonl, loss_curves.png, ckpt_<step>/ (see `calligrax.checkpoint`), and at the end
report.json + REPORT.md: the offline (teacher-forced) errors per character on the validation
demonstrations and, for comparison, on as many training demonstrations.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import functools
import json
import math
import shutil
import sys
import time
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

import calligrax
from calligrax import (
    augment,
    checkpoint,
    cli,
    loss,
    model,
    normalize,
    plots,
    recordings,
    strokes,
)
from calligrax.errors import CalligraxError, ConfigError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "experiments" / "configs"
"""Where the named configs live (the repository's experiments/configs)."""

RUNS_DIR = Path("runs")
LOSS_TERMS = ("mae_t", "mse_t", "mae_r", "mse_r", "mse_image", "kl", "pen")


class TrainingDivergedError(CalligraxError):
    """A loss term or the gradient became NaN or infinite."""


# --------------------------------------------------------------------------------------------
# Config.


TARGETS = ("command", "measured")
"""The choices of `DataConfig.target`."""


@dataclass(frozen=True)
class DataConfig:
    """Which demonstrations, and how they are split.

    Attributes:
      demos: folder of the MCAP demonstrations (generated there when missing).
      characters: the characters, one string.
      per_character: demonstrations per character (indices 0 .. per_character - 1).
      val_per_character: per character, the first this many are validation.
      val_windows: windows of the fixed validation subset scored during training.
      target: what the policy learns to predict for step t + 1: "command", the pose the
        expert commanded (`recordings.expert_command`; the policy's output is executed as a
        command, so this is the action to imitate), or "measured", the pose the pen reached
        (the lagging servo makes a policy trained on it crawl at ~80 % of the expert's speed).
    """

    demos: str = "data/demos"
    characters: str = "一人あ永書"
    per_character: int = 20
    val_per_character: int = 2
    val_windows: int = 256
    target: str = "command"

    def __post_init__(self):
        if self.target not in TARGETS:
            raise ConfigError(f"data.target={self.target!r}: must be one of {', '.join(TARGETS)}")
        if not self.characters or len(set(self.characters)) != len(self.characters):
            raise ConfigError(
                f"data.characters={self.characters!r}: must be non-empty, each character once"
            )
        if self.per_character < 1:
            raise ConfigError(f"data.per_character={self.per_character}: must be >= 1")
        if not 0 <= self.val_per_character < self.per_character:
            raise ConfigError(
                f"data.val_per_character={self.val_per_character}: must be in "
                f"[0, data.per_character - 1 = {self.per_character - 1}]"
            )
        if self.val_windows < 1:
            raise ConfigError(f"data.val_windows={self.val_windows}: must be >= 1")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with global-norm clipping, linear warmup and cosine decay.

    Attributes:
      lr: peak learning rate.
      warmup_steps: linear warmup from 0 to `lr`.
      final_lr_fraction: the cosine decays to `lr` times this at the last step.
      grad_clip: maximum global gradient norm.
      weight_decay: decoupled weight decay of the weight matrices and kernels (not of biases
        and norm parameters).
      b1, b2: Adam's moment decay rates.
    """

    lr: float = 1e-3
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    grad_clip: float = 1.0
    weight_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.999

    def __post_init__(self):
        if not self.lr > 0:
            raise ConfigError(f"optim.lr={self.lr}: must be > 0")
        if self.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps={self.warmup_steps}: must be >= 0")
        if not 0 <= self.final_lr_fraction <= 1:
            raise ConfigError(
                f"optim.final_lr_fraction={self.final_lr_fraction}: must be in [0, 1]"
            )
        if not self.grad_clip > 0:
            raise ConfigError(f"optim.grad_clip={self.grad_clip}: must be > 0")
        if not self.weight_decay >= 0:
            raise ConfigError(f"optim.weight_decay={self.weight_decay}: must be >= 0")
        for name in ("b1", "b2"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"optim.{name}={getattr(self, name)}: must be in [0, 1)")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (written into its folder and every checkpoint).

    Attributes:
      data, model, loss, augment, optim: the sections.
      steps: optimizer updates in all (the cosine schedule spans them).
      batch_size: windows per update.
      log_every: steps per line of metrics.jsonl (means over those steps).
      ckpt_every: steps between checkpoints (one is also written at the end).
      eval_every: steps between scores of the fixed validation subset.
      keep_checkpoints: keep the newest this many checkpoints (0 = all).
      seed: the root of every PRNG key of the run.
      name: prefix of the run folder.
    """

    data: DataConfig = field(default_factory=DataConfig)
    # The CPU default: a window of 4 (not the model's 8) halves the encoder's work per sample;
    # the glyph glimpse, the stroke guide and the glimpse's window on the next 12 units of the
    # stroke (extensions of the paper's model, see ModelConfig.glimpse, .stroke_guide and
    # .glimpse_ahead) are on. The window: measured in closed loop (`eval --seeds 1`, one
    # training run of each), it completed all five characters nominally where every run
    # without it completed three or fewer (README, "What the glimpse shows").
    model: model.ModelConfig = field(
        default_factory=lambda: model.ModelConfig(
            window=4, glimpse=True, stroke_guide=True, glimpse_ahead=12.0
        )
    )
    loss: loss.LossConfig = field(default_factory=loss.LossConfig)
    augment: augment.AugmentConfig = field(default_factory=augment.AugmentConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    # 5600 steps (about 8 minutes on the 2-core CPU) rather than 2800: measured in closed loop
    # (`eval --seeds 1`, one episode per condition), each of six 5600-step runs (seeds 0 to 3,
    # two drift settings) completed three of the five characters nominally; the 2800-step
    # default completed two (README, "What the decoder listens to").
    steps: int = 5600
    batch_size: int = 16
    log_every: int = 25
    ckpt_every: int = 500
    eval_every: int = 250
    keep_checkpoints: int = 3
    seed: int = 0
    name: str = "default"

    def __post_init__(self):
        for name in ("steps", "batch_size", "log_every", "ckpt_every", "eval_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}={getattr(self, name)}: must be >= 1")
        if self.keep_checkpoints < 0:
            raise ConfigError(f"keep_checkpoints={self.keep_checkpoints}: must be >= 0 (0 = all)")
        if not self.name or any(c in self.name for c in "/\\\0") or self.name.startswith("."):
            raise ConfigError(f"name={self.name!r}: must be a plain folder name")


def config_to_dict(cfg: Any) -> dict:
    """A config dataclass -> nested JSON-able dict (tuples as lists)."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            value = config_to_dict(value)
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def _fields(cls: type) -> dict[str, Any]:
    """Field name -> resolved type of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _unknown(where: str, name: str, cls: type) -> ConfigError:
    prefix = f"{where}." if where else ""
    return ConfigError(
        f"unknown config field {prefix + name!r}; valid fields{' of ' + where if where else ''}: "
        + ", ".join(_fields(cls))
    )


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) is tuple:
        return "a list of ints, e.g. 8,16,32"
    return {bool: "true or false", int: "an int", float: "a number", str: "a string"}.get(
        hint, str(hint)
    )


def _coerce(value: Any, hint: Any, where: str) -> Any:  # noqa: PLR0911  (one return per type)
    """A JSON value or a CLI string -> the field's type (ConfigError naming the field)."""
    bad = ConfigError(f"{where}={value!r}: expected {_type_name(hint)}")
    if dataclasses.is_dataclass(hint):
        return config_from_dict(value, hint, where)
    if typing.get_origin(hint) is tuple:
        if isinstance(value, str):
            text = value.strip().strip("[]()")
            value = [v for v in text.replace(" ", "").split(",") if v]
        if not isinstance(value, list | tuple):
            raise bad
        return tuple(
            _coerce(v, typing.get_args(hint)[0], f"{where}[{i}]") for i, v in enumerate(value)
        )
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise bad
    if hint is int:
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if hint is float:
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise bad
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise ConfigError(f"{where}: unsupported config type {hint}")


def config_from_dict(d: Any, cls: type | None = None, where: str = "") -> Any:
    """Nested dict -> config dataclass (`TrainConfig` by default); missing fields keep defaults.

    Raises:
      ConfigError: an unknown field (listing the valid ones) or a value of the wrong type.
    """
    cls = cls or TrainConfig
    if not isinstance(d, dict):
        raise ConfigError(f"{where or 'config'}: expected a JSON object of fields, got {d!r}")
    types = _fields(cls)
    kwargs = {}
    for name, value in d.items():
        if name not in types:
            raise _unknown(where, name, cls)
        kwargs[name] = _coerce(value, types[name], f"{where}.{name}" if where else name)
    return cls(**kwargs)


def _merge(base: dict, overrides: dict, cls: type, where: str = "") -> dict:
    """Deep-merges override dicts into a config dict, checking every name against `cls`."""
    out = dict(base)
    types = _fields(cls)
    for name, value in overrides.items():
        if name not in types:
            raise _unknown(where, name, cls)
        full = f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(types[name]):
            if not isinstance(value, dict):
                raise ConfigError(
                    f"{full} is a section; set its fields, e.g. {full}."
                    f"{next(iter(_fields(types[name])))}=...; fields: "
                    + ", ".join(_fields(types[name]))
                )
            out[name] = _merge(base.get(name, {}), value, types[name], full)
        else:
            out[name] = value
    return out


def parse_override(text: str) -> dict:
    """`"model.latent_dim=32"` -> `{"model": {"latent_dim": "32"}}` (value still a string)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected field=value, e.g. model.latent_dim=32")
    path, value = text.split("=", 1)
    names = path.strip().split(".")
    if not all(names):
        raise ConfigError(f"override {text!r}: bad field name {path!r}")
    nested: dict = {names[-1]: value}
    for name in reversed(names[:-1]):
        nested = {name: nested}
    return nested


def apply_overrides(cfg: TrainConfig, *overrides: dict | str) -> TrainConfig:
    """`cfg` with nested-dict or `field=value` overrides applied in order."""
    d = config_to_dict(cfg)
    for o in overrides:
        d = _merge(d, parse_override(o) if isinstance(o, str) else o, TrainConfig)
    return config_from_dict(d)


def available_configs() -> list[str]:
    """Names of the named configs in `CONFIG_DIR`."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def named_config(name: str) -> dict:
    """The overrides of a named config (or of a .json file path); "description" is dropped."""
    path = Path(name) if name.endswith(".json") else CONFIG_DIR / f"{name}.json"
    if not path.is_file():
        raise ConfigError(
            f"unknown config {name!r}; configs in {CONFIG_DIR}: {', '.join(available_configs())}"
            " (or pass a path to a .json file)"
        )
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"config {path} is not valid JSON: {err}") from None
    if not isinstance(d, dict):
        raise ConfigError(f"config {path}: expected a JSON object of overrides")
    d.pop("description", None)
    return d


def resolve_config(names: Sequence[str] = (), sets: Sequence[str] = ()) -> TrainConfig:
    """The default, then each named config in order, then the `field=value` overrides.

    The run name is the config names joined by "+" ("default" for none) unless a config or an
    override sets `name`.
    """
    cfg = TrainConfig()
    named = [named_config(n) for n in names]
    cfg = apply_overrides(cfg, *named, *sets)
    sets_name = any(parse_override(s).get("name") is not None for s in sets)
    if names and not sets_name and not any("name" in d for d in named):
        cfg = dataclasses.replace(cfg, name="+".join(Path(n).stem for n in names))
    return cfg


# --------------------------------------------------------------------------------------------
# Data.


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class DeviceData:
    """All frames of all demonstrations, on the device (N frames in all, C characters).

    Attributes:
      frames_NxHxWx3: camera frames, uint8 RGB.
      pose_Nx7: normalized poses (`normalize.pose_in`), as measured: the policy's inputs.
      target_Nx7: normalized target poses: frame n's is the pose commanded for step n (the
        expert's command issued at step n - 1; `DataConfig.target`), or pose_Nx7's.
      pen_down_N: float32, 1.0 where the expert's command at frame n presses the pen (zeros
        for models without a pen head).
      time_N: time inputs (`normalize.time_in` of k / control_hz; with
        `ModelConfig.stroke_guide`, of the stroke clock's time, `strokes.clock_steps`).
      start_N: int32, index of the first frame of the frame's demonstration.
      char_N: int32, index of the frame's character into guides_CxSxGxG.
      guide_N: int32, the frame's conditioning slot into guides_CxSxGxG (0 for whole-glyph
        models; the stroke clock's index, `calligrax.strokes`, for stroke-guided ones).
      guides_CxSxGxG: conditioning images per character (`strokes.guide_images`), float32 in
        [0, 1], 1 = ink.
      along_CxSxGxG: where along its stroke each guide pixel is, KanjiVG units
        (`strokes.along_images`; zeros for models without `ModelConfig.glimpse_ahead`).
      progress_N: the progress along the frame's stroke, KanjiVG units
        (`strokes.track_progress` over the demonstration's measured tips; zeros likewise).
      starts_CxSx2: where each guide's stroke starts over the glyph (`strokes.guide_starts`;
        zeros for whole-glyph models).
      norm: the normalization (for `normalize.glyph_uv`, the tip over the glyph).
    """

    frames_NxHxWx3: jax.Array
    pose_Nx7: jax.Array
    target_Nx7: jax.Array
    pen_down_N: jax.Array
    time_N: jax.Array
    start_N: jax.Array
    char_N: jax.Array
    guide_N: jax.Array
    guides_CxSxGxG: jax.Array
    along_CxSxGxG: jax.Array
    progress_N: jax.Array
    starts_CxSx2: jax.Array
    norm: normalize.Normalization


@dataclass(frozen=True, eq=False)
class DemoRef:
    """One loaded demonstration and where it sits in `Dataset.device`.

    Attributes:
      char: its character.
      index: its index among the character's demonstrations.
      split: "train" or "val".
      start: index of its first frame in the device arrays.
      steps: its number of frames T.
    """

    char: str
    index: int
    split: str
    start: int
    steps: int


@dataclass(frozen=True, eq=False)
class Dataset:
    """The device data, the sample indices of each split, and the normalization.

    Attributes:
      device: the frames and their inputs.
      train_idx_M: int32 device array, the frame index t of every training sample (its
        window ends at t, its target is t + 1).
      val_idx_V: the same for the validation demonstrations (host array).
      demos: every demonstration, in device order.
      norm: normalization fitted on the training demonstrations' poses.
      control_hz: the demonstrations' control rate [Hz].
    """

    device: DeviceData
    train_idx_M: jax.Array
    val_idx_V: np.ndarray
    demos: tuple[DemoRef, ...]
    norm: normalize.Normalization
    control_hz: float


def demo_paths(data: DataConfig) -> list[tuple[str, int, Path]]:
    """(character, index, path) of every demonstration the config asks for."""
    return [
        (c, i, recordings.demo_path(data.demos, c, i))
        for c in data.characters
        for i in range(data.per_character)
    ]


def ensure_demos(data: DataConfig, progress: bool = True) -> None:
    """Generates the missing demonstrations through the MJX engine (minutes on a CPU)."""
    missing = [p for _, _, p in demo_paths(data) if not p.is_file()]
    if not missing:
        return
    from calligrax import demos  # noqa: PLC0415  (MJX engine: import only when needed)

    print(
        f"{len(missing)} of {len(demo_paths(data))} demonstrations missing in {data.demos}: "
        "generating them with the expert (a few minutes on a CPU)",
        flush=True,
    )
    demos.generate(data.characters, data.per_character, data.demos, progress=progress)


def build_dataset(
    demos: Sequence[tuple[str, int, recordings.Demo]],
    cfg: TrainConfig,
    norm: normalize.Normalization | None = None,
) -> Dataset:
    """Puts demonstrations on the device.

    Args:
      demos: (character, index, demo) triples.
      cfg: the config (split, image and glyph sizes).
      norm: the normalization; fitted on the training demonstrations when None (a resumed run
        passes its checkpoint's).

    Raises:
      ConfigError: images that do not match `cfg.model.image_size`, mixed control rates, a
        demonstration shorter than 2 steps, or a split without demonstrations.
    """
    size = cfg.model.image_size
    chars = list(cfg.data.characters)
    guided = cfg.model.stroke_guide
    refs, frames, poses, targets, pens, times, starts, char_ids, guide_ids = ([] for _ in range(9))
    clocks = []
    control_hz = None
    box = None
    start = 0
    for c, i, demo in demos:
        where = f"demonstration {i} of {c!r} ({recordings.demo_path(cfg.data.demos, c, i)})"
        if demo.image_hw != (size, size):
            raise ConfigError(
                f"{where} has {demo.image_hw[0]}x{demo.image_hw[1]} images; model.image_size="
                f"{size} must match (set model.image_size={demo.image_hw[0]} or record at {size})"
            )
        if demo.steps < 2:
            raise ConfigError(
                f"{where} has {demo.steps} step(s): need >= 2 (an input and a target)"
            )
        try:
            demo_box = recordings.writing_box(demo)
        except recordings.RecordingError as e:
            raise ConfigError(f"{where}: {e}") from None
        if box is None:
            box = demo_box
        elif demo_box != box:
            raise ConfigError(f"{where} was written in the box {demo_box}, the others in {box}")
        if control_hz is None:
            control_hz = float(demo.control_hz)
        elif demo.control_hz != control_hz:
            raise ConfigError(f"{where} is at {demo.control_hz} Hz, the others at {control_hz} Hz")
        split = "val" if i < cfg.data.val_per_character else "train"
        refs.append(DemoRef(c, i, split, start, demo.steps))
        frames.append(demo.image_TxHxWx3)
        poses.append(demo.pose_Tx7)
        try:
            targets.append(
                recordings.expert_command(demo) if cfg.data.target == "command" else demo.pose_Tx7
            )
            pens.append(
                recordings.expert_pen_down(demo)
                if cfg.model.pen_head
                else np.zeros(demo.steps, bool)
            )
        except recordings.RecordingError as e:
            raise ConfigError(f"{where}: {e}") from None
        steps = np.arange(demo.steps)
        if guided:
            # The stroke clock as the planner will hold it at each step (calligrax.strokes).
            clock_T = strokes.count_strokes(pens[-1])
            clocks.append(clock_T)
            guide_ids.append(clock_T.index)
            times.append(strokes.clock_steps(clock_T, steps, cfg.model.stroke_time) / control_hz)
        else:
            guide_ids.append(np.zeros(demo.steps, np.int32))
            times.append(steps / control_hz)
        starts.append(np.full(demo.steps, start, np.int32))
        char_ids.append(np.full(demo.steps, chars.index(c), np.int32))
        start += demo.steps
    for split in ("train", "val"):
        if split == "train" or cfg.data.val_per_character:
            if not any(r.split == split for r in refs):
                raise ConfigError(f"no {split} demonstrations among the {len(refs)} given")

    def train_concat(arrays):
        return np.concatenate([a for a, r in zip(arrays, refs) if r.split == "train"])

    norm = norm or normalize.fit(
        train_concat(poses),
        targets_Nx7=train_concat(targets),
        pen_down_N=train_concat(pens),
        box_center_xy=box[0],
        box_size=box[1],
    )

    slots = strokes.guide_slots(chars, guided)

    def indices(split: str) -> np.ndarray:
        found = [np.arange(r.start, r.start + r.steps - 1) for r in refs if r.split == split]
        return np.concatenate(found).astype(np.int32) if found else np.zeros(0, np.int32)

    guides_CxSxGxG = np.stack(
        [strokes.guide_images(c, cfg.model.glyph_size, guided, slots) for c in chars]
    )
    size = cfg.model.glyph_size
    along_CxSxGxG = np.zeros_like(guides_CxSxGxG)
    progress = [np.zeros(r.steps, np.float32) for r in refs]
    if cfg.model.glimpse_ahead > 0:
        along_CxSxGxG = np.stack([strokes.along_images(c, size, slots) for c in chars])
        paths = {c: strokes.stroke_paths(c, slots) for c in chars}
        for k, r in enumerate(refs):
            # The progress as the planner will track it, from the same measured tips.
            tip_uv_Tx2 = normalize.glyph_uv(norm, normalize.pose_in(norm, jnp.asarray(poses[k])))
            progress[k] = strokes.track_progress(tip_uv_Tx2, pens[k], clocks[k], *paths[r.char])
    device = DeviceData(
        frames_NxHxWx3=jnp.asarray(np.concatenate(frames)),
        pose_Nx7=normalize.pose_in(norm, jnp.asarray(np.concatenate(poses))),
        target_Nx7=normalize.pose_in(norm, jnp.asarray(np.concatenate(targets))),
        pen_down_N=jnp.asarray(np.concatenate(pens), jnp.float32),
        time_N=normalize.time_in(norm, np.concatenate(times)),
        start_N=jnp.asarray(np.concatenate(starts)),
        char_N=jnp.asarray(np.concatenate(char_ids)),
        guide_N=jnp.asarray(np.minimum(np.concatenate(guide_ids), slots - 1), jnp.int32),
        guides_CxSxGxG=jnp.asarray(guides_CxSxGxG),
        along_CxSxGxG=jnp.asarray(along_CxSxGxG),
        progress_N=jnp.asarray(np.concatenate(progress)),
        starts_CxSx2=jnp.asarray(np.stack([strokes.guide_starts(c, guided, slots) for c in chars])),
        norm=norm,
    )
    return Dataset(
        device=device,
        train_idx_M=jnp.asarray(indices("train")),
        val_idx_V=indices("val"),
        demos=tuple(refs),
        norm=norm,
        control_hz=control_hz,
    )


def load_dataset(cfg: TrainConfig, norm: normalize.Normalization | None = None, progress=True):
    """Reads (generating first when missing) the demonstrations of `cfg.data` -> `Dataset`."""
    ensure_demos(cfg.data, progress)
    paths = demo_paths(cfg.data)
    bar = tqdm(paths, desc="reading demonstrations", unit="demo", disable=not progress, leave=False)
    demos = [(c, i, recordings.read_demo(p)) for c, i, p in bar]
    return build_dataset(demos, cfg, norm)


def gather_batch(data: DeviceData, t_B: jax.Array, window: int, ahead: float = 0.0) -> model.Batch:
    """The training windows ending at frames t_B (with targets t_B + 1), gathered on the device.

    Window slot j (oldest first) holds frame max(start, t - (W - 1) + j): before the
    demonstration's start the first frame repeats, as online (`calligrax.model`).
    """
    offsets_W = jnp.arange(window, dtype=jnp.int32) - (window - 1)
    idx_BxW = jnp.maximum(t_B[:, None] + offsets_W, data.start_N[t_B][:, None])
    batch = model.Batch(
        image_BxTxHxWx3=normalize.image_in(data.frames_NxHxWx3[idx_BxW]),
        pose_BxTx7=data.pose_Nx7[idx_BxW],
        glyph_BxGxG=data.guides_CxSxGxG[data.char_N[t_B], data.guide_N[t_B]],
        time_BxT=data.time_N[idx_BxW],
        next_pose_Bx7=data.target_Nx7[t_B + 1],
        next_image_BxHxWx3=normalize.image_in(data.frames_NxHxWx3[t_B + 1]),
        next_pen_down_B=data.pen_down_N[t_B + 1],
    )
    return with_pen_inputs(data, batch, t_B, ahead)


def with_pen_inputs(
    data: DeviceData, batch: model.Batch, t_B: jax.Array, ahead: float = 0.0
) -> model.Batch:
    """`batch` with the inputs that follow from its last pose: where the glimpse looks and the
    offset to the stroke's start (recomputed after augmentation: a drifted pose sees the glyph
    shifted, as a closed loop that has drifted does), and what the glimpse samples: the
    stroke's next part from the demonstration's progress along it with `ahead` > 0
    (`ModelConfig.glimpse_ahead`, `strokes.ahead_window`), else the guide itself."""
    last_pose_Bx7 = batch.pose_BxTx7[:, -1]
    char_B, slot_B = data.char_N[t_B], data.guide_N[t_B]
    start_Bx2 = data.starts_CxSx2[char_B, slot_B]
    guide_BxGxG = data.guides_CxSxGxG[char_B, slot_B]
    glimpse_BxGxG = guide_BxGxG
    if ahead > 0:  # `ModelConfig.glimpse_ahead`: the stroke's next part from the progress
        glimpse_BxGxG = jax.vmap(strokes.ahead_window, in_axes=(0, 0, 0, None))(
            guide_BxGxG, data.along_CxSxGxG[char_B, slot_B], data.progress_N[t_B], ahead
        )
    return dataclasses.replace(
        batch,
        pen_uv_Bx2=normalize.glimpse_uv(data.norm, last_pose_Bx7),
        to_start_Bx2=normalize.offset_to_uv(data.norm, last_pose_Bx7, start_Bx2),
        glimpse_BxGxG=glimpse_BxGxG,
    )


# --------------------------------------------------------------------------------------------
# The step.


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TrainState:
    """What a step updates (and donates).

    Attributes:
      params: policy parameters (the `model.init_policy` pytree).
      opt_state: optax state over the flat parameter vector (see `ParamLayout`).
      step: int32 scalar, updates done.
    """

    params: Any
    opt_state: Any
    step: jax.Array


@dataclass(frozen=True, eq=False)
class ParamLayout:
    """The parameter pytree as one flat vector: weight matrices and kernels first, then the rest.

    The optimizer works on that vector, not leaf by leaf: XLA:CPU (jax 0.10) compiles an optax
    update over the 64 leaves of even the tiny test model about 6x slower than over one vector
    (7.9 s against 1.3 s, measured), which dominated the compile of a step. Leaves with
    ndim >= 2 come first, so the weight-decay mask is just `index < decayed`.

    Attributes:
      treedef: the pytree structure.
      shapes: every leaf's shape, in tree order.
      order: tree-order leaf indices in vector order.
      decayed: number of vector entries (a prefix) under weight decay.
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    order: tuple[int, ...]
    decayed: int

    @classmethod
    def of(cls, params: Any) -> ParamLayout:
        """The layout of a parameter pytree (arrays or `jax.ShapeDtypeStruct`s)."""
        leaves, treedef = jax.tree.flatten(params)
        shapes = tuple(tuple(x.shape) for x in leaves)
        order = tuple(sorted(range(len(leaves)), key=lambda i: len(shapes[i]) < 2))
        decayed = sum(math.prod(shapes[i]) for i in order if len(shapes[i]) >= 2)
        return cls(treedef, shapes, order, decayed)

    @property
    def size(self) -> int:
        """Length of the flat vector."""
        return sum(math.prod(s) for s in self.shapes)

    def flatten(self, params: Any) -> jax.Array:
        """Pytree -> flat_P."""
        leaves = jax.tree.leaves(params)
        return jnp.concatenate([jnp.ravel(leaves[i]) for i in self.order])

    def unflatten(self, flat_P: jax.Array) -> Any:
        """flat_P -> pytree."""
        sizes = [math.prod(self.shapes[i]) for i in self.order]
        parts = jnp.split(flat_P, np.cumsum(sizes)[:-1])
        leaves = [None] * len(self.shapes)
        for i, part in zip(self.order, parts, strict=True):
            leaves[i] = part.reshape(self.shapes[i])
        return jax.tree.unflatten(self.treedef, leaves)


def lr_schedule(optim: OptimConfig, total_steps: int) -> optax.Schedule:
    """Linear warmup to `optim.lr`, then cosine decay to `lr * final_lr_fraction` at the end."""
    warmup = min(optim.warmup_steps, max(total_steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=optim.lr,
        warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1),
        end_value=optim.lr * optim.final_lr_fraction,
    )


def _decay_prefix(weight_decay: float, decayed: int) -> optax.GradientTransformation:
    """AdamW's decoupled weight decay on the first `decayed` entries of a flat vector."""

    def init(params):
        del params
        return optax.EmptyState()

    def update(updates, state, params):
        mask = jnp.arange(updates.shape[0]) < decayed
        return updates + jnp.where(mask, weight_decay * params, 0.0), state

    return optax.GradientTransformation(init, update)


def make_optimizer(
    optim: OptimConfig, total_steps: int, layout: ParamLayout
) -> optax.GradientTransformation:
    """AdamW on the flat parameter vector of `layout`: global-norm clipping, Adam, weight decay
    of the weights and kernels (not biases and norm parameters), the learning-rate schedule
    (the same chain as `optax.adamw` with a mask)."""
    return optax.chain(
        optax.clip_by_global_norm(optim.grad_clip),
        optax.scale_by_adam(b1=optim.b1, b2=optim.b2),
        _decay_prefix(optim.weight_decay, layout.decayed),
        optax.scale_by_learning_rate(lr_schedule(optim, total_steps)),
    )


def init_state(key: jax.Array, cfg: TrainConfig) -> TrainState:
    """Fresh parameters and optimizer state at step 0."""
    params = model.init_policy(key, cfg.model)
    layout = ParamLayout.of(params)
    opt_state = make_optimizer(cfg.optim, cfg.steps, layout).init(layout.flatten(params))
    return TrainState(params, opt_state, jnp.zeros((), jnp.int32))


# Traces of the step function by its static config: a Python side effect runs only while jax
# traces, so the count stays 1 however many steps run (the test of "compiles once").
_TRACES: collections.Counter = collections.Counter()


@functools.partial(jax.jit, static_argnames=("step_cfg",), donate_argnums=0)
def _train_step(
    state: TrainState,
    key: jax.Array,
    data: DeviceData,
    train_idx_M: jax.Array,
    *,
    step_cfg: tuple,
) -> tuple[TrainState, dict[str, jax.Array]]:
    _TRACES[step_cfg] += 1
    model_cfg, loss_cfg, augment_cfg, optim_cfg, steps, batch_size = step_cfg
    k_batch, k_augment, k_latent = jax.random.split(jax.random.fold_in(key, state.step), 3)
    t_B = train_idx_M[jax.random.randint(k_batch, (batch_size,), 0, train_idx_M.shape[0])]
    batch = gather_batch(data, t_B, model_cfg.window, model_cfg.glimpse_ahead)
    batch = with_pen_inputs(
        data, augment.augment(k_augment, augment_cfg, batch), t_B, model_cfg.glimpse_ahead
    )
    grad_fn = jax.value_and_grad(loss.loss_fn, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, model_cfg, loss_cfg, batch, k_latent)
    layout = ParamLayout.of(state.params)
    flat_params, flat_grads = layout.flatten(state.params), layout.flatten(grads)
    optimizer = make_optimizer(optim_cfg, steps, layout)
    updates, opt_state = optimizer.update(flat_grads, state.opt_state, flat_params)
    params = layout.unflatten(flat_params + updates)
    metrics = {
        **metrics,
        "grad_norm": jnp.linalg.norm(flat_grads),
        "lr": lr_schedule(optim_cfg, steps)(state.step),
    }
    return TrainState(params, opt_state, state.step + 1), metrics


class TrainStep:
    """`train_step(state, key) -> (state, metrics)`: one jitted, state-donating update.

    Inside the one jit: per-step key `fold_in(key, state.step)` split into batch, augmentation
    and latent-sample keys; uniform sampling of training windows; the device gather;
    `augment.augment`; `loss.loss_fn` and its gradient; the optax update. The jitted function
    is module level with the config static, so runs of one config in one process (a resume,
    the tests) share its compilation.
    """

    def __init__(self, cfg: TrainConfig, dataset: Dataset):
        self.cfg = cfg
        self.step_cfg = (cfg.model, cfg.loss, cfg.augment, cfg.optim, cfg.steps, cfg.batch_size)
        self._data = dataset.device
        self._train_idx = dataset.train_idx_M

    @property
    def trace_count(self) -> int:
        """How often the step of this config has been traced in this process."""
        return _TRACES[self.step_cfg]

    def __call__(self, state: TrainState, key: jax.Array) -> tuple[TrainState, dict]:
        return _train_step(state, key, self._data, self._train_idx, step_cfg=self.step_cfg)


def check_finite(step: int, metrics: dict[str, float], lr: float) -> None:
    """Raises `TrainingDivergedError` naming the step and the non-finite terms."""
    bad = [f"{k}={v}" for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise TrainingDivergedError(
            f"training diverged at step {step}: {', '.join(bad)} (non-finite); nothing of this "
            f"state was saved; lower optim.lr (now {lr:g}) or optim.grad_clip, or resume from "
            "the last checkpoint"
        )


# --------------------------------------------------------------------------------------------
# Offline (teacher-forced) evaluation.


def _rotation_angle_deg(q_pred_Bx4: jax.Array, q_Bx4: jax.Array) -> jax.Array:
    """Sign-invariant rotation angle between unit quaternions, degrees.

    For unit q, p with relative rotation angle a: |p - q| = 2 sin(a / 4) for the nearer sign,
    so a = 4 asin(min(|p - q|, |p + q|) / 2), accurate at small angles (acos(|<p, q>|) is not
    in float32).
    """
    d = jnp.minimum(
        jnp.linalg.norm(q_pred_Bx4 - q_Bx4, axis=-1), jnp.linalg.norm(q_pred_Bx4 + q_Bx4, axis=-1)
    )
    return jnp.degrees(4.0 * jnp.arcsin(jnp.clip(d / 2.0, 0.0, 1.0)))


@functools.partial(jax.jit, static_argnames=("model_cfg",))
def _window_errors(
    params: Any,
    data: DeviceData,
    norm: normalize.Normalization,
    t_C: jax.Array,
    *,
    model_cfg: model.ModelConfig,
) -> dict[str, jax.Array]:
    batch = gather_batch(data, t_C, model_cfg.window, model_cfg.glimpse_ahead)
    out = model.policy_apply(params, model_cfg, batch, None, train=False)
    pred, target = out["next_pose_Bx7"], batch.next_pose_Bx7
    err_t = pred[:, :3] - target[:, :3]
    err_r = pred[:, 3:] - loss.nearest_quaternion(pred[:, 3:], target[:, 3:])
    world_pred = normalize.pose_out(norm, pred)
    world_target = normalize.pose_out(norm, target)
    world_last = normalize.pose_out(norm, batch.pose_BxTx7[:, -1])
    kl = (
        jnp.mean(loss.gaussian_kl(out["mu_BxTxZ"], out["logstd_BxTxZ"]), axis=-1)
        if model_cfg.variational
        else jnp.zeros(t_C.shape)
    )
    return {
        "mae_t": jnp.mean(jnp.abs(err_t), axis=-1),
        "mse_t": jnp.mean(err_t**2, axis=-1),
        "mae_r": jnp.mean(jnp.abs(err_r), axis=-1),
        "mse_r": jnp.mean(err_r**2, axis=-1),
        "mse_image": jnp.mean(
            (out["next_image_BxHxWx3"] - batch.next_image_BxHxWx3) ** 2, axis=(1, 2, 3)
        ),
        "kl": kl,
        "trans_err_mm": 1e3 * jnp.linalg.norm(world_pred[:, :3] - world_target[:, :3], axis=-1),
        "rot_err_deg": _rotation_angle_deg(world_pred[:, 3:], world_target[:, 3:]),
        "hold_err_mm": 1e3 * jnp.linalg.norm(world_last[:, :3] - world_target[:, :3], axis=-1),
        **_pen_errors(out, batch, model_cfg),
    }


def _pen_errors(out: dict, batch: model.Batch, model_cfg: model.ModelConfig) -> dict:
    """Per window: the pen-down BCE and whether the head's decision (logit > 0) is right."""
    if not model_cfg.pen_head:
        zeros = jnp.zeros(batch.next_pose_Bx7.shape[0])
        return {"pen": zeros, "pen_correct": jnp.full_like(zeros, jnp.nan)}
    logit, label = out["pen_logit_B"], batch.next_pen_down_B
    return {
        "pen": loss.pen_bce(logit, label),
        "pen_correct": ((logit > 0) == (label > 0.5)).astype(jnp.float32),
    }


class Evaluator:
    """Per-window offline errors of the policy in evaluation mode (z = mu, no augmentation).

    One jit over a fixed chunk of windows (the last one padded), so it compiles once. Per
    window: the unweighted loss terms as `loss.loss_fn` defines them (means over components;
    the KL with the encoder's mu and sigma), the translation error [mm] and the rotation
    angle [deg] of the predicted next pose in the world frame, the image MSE, and the error of
    holding the last pose (a no-motion baseline) [mm].
    """

    def __init__(self, cfg: TrainConfig, dataset: Dataset, chunk: int | None = None):
        self.cfg = cfg
        self.chunk = chunk or max(cfg.batch_size, 64)
        self._data = dataset.device
        self._norm = dataset.norm

    def _chunk(self, params: Any, t_C: np.ndarray) -> dict[str, jax.Array]:
        return _window_errors(
            params, self._data, self._norm, jnp.asarray(t_C), model_cfg=self.cfg.model
        )

    def per_window(self, params: Any, t_V: np.ndarray) -> dict[str, np.ndarray]:
        """The errors of every window ending at frames t_V, host arrays of shape (V,)."""
        t_V = np.asarray(t_V, np.int32)
        n = len(t_V)
        padded = np.resize(t_V, -(-n // self.chunk) * self.chunk)  # repeats t_V to fill
        parts = [
            self._chunk(params, padded[s : s + self.chunk])
            for s in range(0, len(padded), self.chunk)
        ]
        parts = jax.device_get(parts)
        return {k: np.concatenate([p[k] for p in parts])[:n] for k in parts[0]}

    def summary(self, params: Any, t_V: np.ndarray) -> dict[str, float]:
        """Means over windows: loss terms, weighted `loss`, RMSE [mm], mean angle [deg]."""
        e = self.per_window(params, t_V)
        return _summarize(e, self.cfg.loss)


def _summarize(e: dict[str, np.ndarray], loss_cfg: loss.LossConfig) -> dict[str, float]:
    out = {k: float(np.mean(e[k], dtype=np.float64)) for k in LOSS_TERMS}
    out["loss"] = sum(getattr(loss_cfg, k) * out[k] for k in LOSS_TERMS)
    out["trans_rmse_mm"] = float(np.sqrt(np.mean(np.square(e["trans_err_mm"], dtype=np.float64))))
    out["rot_err_deg"] = float(np.mean(e["rot_err_deg"], dtype=np.float64))
    out["rot_err_p95_deg"] = float(np.percentile(e["rot_err_deg"], 95))
    out["image_mse"] = out["mse_image"]
    out["hold_rmse_mm"] = float(np.sqrt(np.mean(np.square(e["hold_err_mm"], dtype=np.float64))))
    out["pen_accuracy"] = float(np.mean(e["pen_correct"], dtype=np.float64))  # NaN: no head
    out["windows"] = len(e["trans_err_mm"])
    return out


def offline_report(evaluator: Evaluator, params: Any, dataset: Dataset) -> dict[str, Any]:
    """Teacher-forced errors per character on the validation demonstrations and on as many
    training demonstrations (the first of each character), plus "all" rows."""
    cfg = evaluator.cfg
    n_val = cfg.data.val_per_character
    report: dict[str, Any] = {}
    for split, keep in (
        ("val", lambda r: r.split == "val"),
        ("train", lambda r: r.split == "train" and r.index < n_val + max(n_val, 1)),
    ):
        rows = {}
        refs = [r for r in dataset.demos if keep(r)]
        if not refs:
            continue
        t_V = np.concatenate([np.arange(r.start, r.start + r.steps - 1) for r in refs])
        char_V = np.concatenate([np.full(r.steps - 1, r.char) for r in refs])
        e = evaluator.per_window(params, t_V)
        for c in cfg.data.characters:
            mask = char_V == c
            if mask.any():
                rows[c] = _summarize({k: v[mask] for k, v in e.items()}, cfg.loss)
                rows[c]["demos"] = sum(r.char == c for r in refs)
        rows["all"] = _summarize(e, cfg.loss)
        rows["all"]["demos"] = len(refs)
        report[split] = rows
    return report


# --------------------------------------------------------------------------------------------
# The run.


def _default_run_dir(cfg: TrainConfig) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return RUNS_DIR / f"{cfg.name}-{stamp}"


def prepare_run_dir(run_dir: Path, overwrite: bool) -> Path:
    """Creates the run folder, refusing a non-empty one unless `overwrite` (which empties it)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ConfigError(f"run folder {run_dir} exists and is not a folder")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        if not overwrite:
            raise ConfigError(
                f"run folder {run_dir} exists and is not empty: pass --overwrite to replace it, "
                f"or --resume {run_dir} to continue it"
            )
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _read_metrics(path: Path, max_step: int | None = None) -> list[dict]:
    if not path.is_file():
        return []
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in records if max_step is None or r["step"] <= max_step]


def _write_json(path: Path, obj: Any) -> None:
    recordings.write_text_atomic(
        path, json.dumps(obj, indent=1, ensure_ascii=False, allow_nan=True) + "\n"
    )


@dataclass(frozen=True)
class RunResult:
    """What `run` returns.

    Attributes:
      run_dir: the run folder.
      state: the final train state (host arrays are not fetched).
      step: updates done.
      report: the offline report (None when stopped early by `stop_at`).
      steps_per_s: measured over the steps after the first (compile) one.
      trace_count: traces of the train step during this run (1 when it compiled once, 0 when
        this process had already compiled it for the same config).
    """

    run_dir: Path
    state: TrainState
    step: int
    report: dict | None
    steps_per_s: float
    trace_count: int


def run(
    cfg: TrainConfig,
    run_dir: str | Path | None = None,
    resume: str | Path | None = None,
    overwrite: bool = False,
    stop_at: int | None = None,
    progress: bool = True,
    dataset: Dataset | None = None,
) -> RunResult:
    """Trains (or continues training) a policy and writes its run folder.

    Args:
      cfg: the config (for a resume, the checkpoint's config with any overrides).
      run_dir: the folder; default `runs/<name>-<timestamp>` (a resume: the resumed folder).
      resume: a run folder or checkpoint to continue from (its model must equal cfg.model).
      overwrite: empty an existing non-empty `run_dir` instead of refusing it.
      stop_at: stop (with a checkpoint, without the report) after this many updates, as an
        interrupted run would; `cfg.steps` still sets the schedule.
      progress: show progress bars.
      dataset: prebuilt device data (tests); loaded from `cfg.data` when None.

    Raises:
      ConfigError, CheckpointError, RecordingError, TrainingDivergedError.
    """
    t_start = time.perf_counter()
    k_init, k_train, k_val = jax.random.split(jax.random.key(cfg.seed), 3)
    del k_val  # reserved: evaluation is deterministic (z = mu, fixed windows)
    ckpt = None
    if resume is not None:
        ckpt = checkpoint.load_checkpoint(resume, expect_config=cfg)
        if ckpt.step >= cfg.steps:
            raise ConfigError(
                f"{ckpt.path} is at step {ckpt.step} >= steps={cfg.steps}: pass --steps N with "
                f"N > {ckpt.step} to train further"
            )
        run_dir = Path(run_dir) if run_dir is not None else ckpt.path.parent
        if run_dir.resolve() != ckpt.path.parent.resolve():
            run_dir = prepare_run_dir(run_dir, overwrite)
    else:
        run_dir = prepare_run_dir(Path(run_dir) if run_dir else _default_run_dir(cfg), overwrite)

    if dataset is None:
        dataset = load_dataset(cfg, ckpt.norm if ckpt else None, progress)
    if ckpt is not None:
        state = TrainState(ckpt.params, ckpt.opt_state, jnp.asarray(ckpt.step, jnp.int32))
        key = ckpt.key
        start = ckpt.step
    else:
        state = init_state(k_init, cfg)
        key = k_train
        start = 0
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    _write_json(run_dir / "config.json", config_to_dict(cfg))
    metrics_path = run_dir / "metrics.jsonl"
    records = _read_metrics(metrics_path, max_step=start)  # drop what came after the checkpoint
    recordings.write_text_atomic(metrics_path, "".join(json.dumps(r) + "\n" for r in records))

    train_step = TrainStep(cfg, dataset)
    traces_before = train_step.trace_count
    evaluator = Evaluator(cfg, dataset)
    val_t = dataset.val_idx_V
    if len(val_t) > cfg.data.val_windows:
        val_t = val_t[np.linspace(0, len(val_t) - 1, cfg.data.val_windows).round().astype(int)]

    sums: dict[str, float] = {}
    count = 0
    t_first = None
    bar = tqdm(total=end, initial=start, desc=cfg.name, unit="step", disable=not progress)

    def handle(step: int, metrics: dict) -> None:
        nonlocal sums, count
        fetched = jax.device_get(metrics)
        values = {k: float(fetched[k]) for k in ("loss", *LOSS_TERMS, "grad_norm", "lr")}
        check_finite(step, values, cfg.optim.lr)
        for k, v in values.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
        bar.update(1)
        if step % cfg.log_every == 0 or step == end:
            mean = {k: v / count for k, v in sums.items()}
            rate = (step - start - 1) / (time.perf_counter() - t_first) if t_first else 0.0
            record = {"step": step, "split": "train", **mean, "steps_per_s": rate}
            records.append(record)
            with metrics_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
            bar.set_postfix({k: f"{mean[k]:.3g}" for k in ("loss", *LOSS_TERMS)}, refresh=False)
            sums, count = {}, 0

    def validate(step: int, params: Any) -> None:
        if not len(val_t):
            return
        record = {"step": step, "split": "val", **evaluator.summary(params, val_t)}
        records.append(record)
        with metrics_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        plots.loss_curves(records, run_dir / "loss_curves.png", title=run_dir.name)

    pending = None
    for i in range(start, end):
        state, metrics = train_step(state, key)
        if t_first is None:
            jax.block_until_ready(metrics)
            t_first = time.perf_counter()
        # Fetch the previous step's metrics only now, with this step already dispatched.
        if pending is not None:
            handle(*pending)
        pending = (i + 1, metrics)
        step = i + 1
        due_ckpt = step % cfg.ckpt_every == 0 or step == end
        due_eval = step % cfg.eval_every == 0 or step == end
        if due_ckpt or due_eval:
            handle(*pending)  # the NaN guard sees this step before anything is saved
            pending = None
            if due_eval:
                validate(step, state.params)
            if due_ckpt:
                checkpoint.save_checkpoint(
                    run_dir, step, state.params, state.opt_state, key, cfg, dataset.norm
                )
                checkpoint.prune_checkpoints(run_dir, cfg.keep_checkpoints)
    if pending is not None:
        handle(*pending)
    bar.close()
    steps_done = end - start
    elapsed = time.perf_counter() - t_first if t_first else 0.0
    steps_per_s = (steps_done - 1) / elapsed if steps_done > 1 and elapsed > 0 else 0.0
    plots.loss_curves(records, run_dir / "loss_curves.png", title=run_dir.name)

    report = None
    if end == cfg.steps:
        report = {
            "run_dir": str(run_dir),
            "config": cfg.name,
            "step": end,
            "steps_per_s": steps_per_s,
            "samples_per_s": steps_per_s * cfg.batch_size,
            "wall_s": time.perf_counter() - t_start,
            # CPU seconds of the process (all threads): on a shared machine, wall time alone
            # says little about what the same run takes on an idle one.
            "process_cpu_s": time.process_time(),
            "train_step_traces": train_step.trace_count - traces_before,
            "device": str(jax.devices()[0].device_kind),
            "calligrax_version": calligrax.__version__,
            "offline": offline_report(evaluator, state.params, dataset),
        }
        _write_json(run_dir / "report.json", report)
        recordings.write_text_atomic(run_dir / "REPORT.md", report_markdown(report, cfg))
    traces = train_step.trace_count - traces_before
    return RunResult(run_dir, state, end, report, steps_per_s, traces)


def report_markdown(report: dict, cfg: TrainConfig) -> str:
    """REPORT.md: the offline errors per character as tables."""
    lines = [
        f"# Training report: {Path(report['run_dir']).name}",
        "",
        f"Config `{cfg.name}`, {report['step']} steps of batch {cfg.batch_size} on "
        f"{report['device']}: {report['steps_per_s']:.2f} steps/s "
        f"({report['samples_per_s']:.0f} samples/s), {report['wall_s'] / 60:.1f} min in all.",
        "",
        "Offline (teacher-forced) errors of the next-pose prediction: the recorded window in, "
        "z = mu, no augmentation. Translation RMSE over windows of the 3D tip error; rotation: "
        "the sign-invariant angle between the predicted and recorded pen orientation; image: "
        "MSE of the predicted next camera frame in [0, 1]. `hold` is the RMSE of predicting "
        "no motion (the last pose), for scale.",
    ]
    for split, title in (
        ("val", "Validation demonstrations"),
        ("train", "Training demonstrations"),
    ):
        rows = report["offline"].get(split)
        if not rows:
            continue
        lines += [
            "",
            f"## {title}",
            "",
            "| character | demos | windows | translation RMSE [mm] | rotation mean [deg] "
            "| rotation p95 [deg] | image MSE | hold RMSE [mm] | pen-down accuracy |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for c, r in rows.items():
            lines.append(
                f"| {c} | {r['demos']} | {r['windows']} | {r['trans_rmse_mm']:.2f} | "
                f"{r['rot_err_deg']:.2f} | {r['rot_err_p95_deg']:.2f} | {r['image_mse']:.5f} | "
                f"{r['hold_rmse_mm']:.2f} | {r.get('pen_accuracy', float('nan')):.3f} |"
            )
    lines += ["", "Loss curves: loss_curves.png; per-step metrics: metrics.jsonl.", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# CLI.


def main(argv: Sequence[str] | None = None) -> int:
    """Trains the policy on the expert demonstrations (generating them first when missing)."""
    parser = cli.ArgumentParser(prog="python -m calligrax.train", description=main.__doc__)
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="NAME",
        help=f"named config from experiments/configs ({', '.join(available_configs())}) or a "
        ".json path; repeat to stack; default: 'default' on a CPU, 'full' on a GPU",
    )
    parser.add_argument("--steps", type=int, help="total optimizer steps (overrides the config)")
    parser.add_argument("--out", help="run folder (default runs/<name>-<timestamp>)")
    parser.add_argument(
        "--resume", metavar="DIR", help="continue a run folder from its newest checkpoint"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    parser.add_argument(
        "--stop-at", type=int, metavar="N", help="stop after N steps (with a checkpoint)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. --set model.latent_dim=32 (repeatable)",
    )
    parser.add_argument("overrides", nargs="*", metavar="FIELD=VALUE", help="as --set")
    args = parser.parse_args(argv)

    sets = [*args.set, *args.overrides]
    if args.steps is not None:
        sets.append(f"steps={args.steps}")
    if args.resume:
        if args.config:
            raise ConfigError(
                "--resume continues with the run's saved config: drop --config, use --set"
            )
        meta = checkpoint.read_meta(args.resume)
        cfg = apply_overrides(config_from_dict(meta["config"]), *sets)
    else:
        names = args.config
        if not names and jax.default_backend() == "gpu":
            print("GPU found and no --config given: training the 'full' config")
            names = ["full"]
        cfg = resolve_config(names, sets)
    result = run(
        cfg,
        run_dir=args.out,
        resume=args.resume,
        overwrite=args.overwrite,
        stop_at=args.stop_at,
        progress=not args.no_progress,
    )
    print(f"run folder: {result.run_dir} (step {result.step}, {result.steps_per_s:.2f} steps/s)")
    if result.report is not None:
        for split in ("val", "train"):
            r = result.report["offline"].get(split, {}).get("all")
            if r:
                print(
                    f"{split}: translation RMSE {r['trans_rmse_mm']:.2f} mm (hold "
                    f"{r['hold_rmse_mm']:.2f}), rotation {r['rot_err_deg']:.2f} deg, image MSE "
                    f"{r['image_mse']:.5f} over {r['windows']} windows"
                )
        print(f"per character: {result.run_dir / 'REPORT.md'}")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
