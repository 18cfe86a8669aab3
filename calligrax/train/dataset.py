"""The demonstrations on the device, and the training windows gathered from them."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from calligrax.data import demo as data_demo
from calligrax.data import folders, generate
from calligrax.errors import ConfigError, RecordingError
from calligrax.policy import normalize, strokes
from calligrax.policy.inputs import Batch
from calligrax.task import dart, glyphs
from calligrax.train.config import DataConfig, TrainConfig
from calligrax.world import engine as world_engine
from calligrax.world import scene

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
        expert's command issued at step n - 1; docs/decisions.md#data-target).
      pen_down_N: float32, 1.0 where the expert's command at frame n presses the pen (zeros
        for models without a pen head).
      time_N: time inputs (`normalize.time_in` of k / control_hz; with
        `ModelConfig.stroke_guide`, of the stroke clock's time, `strokes.clock_steps`).
      start_N: int32, index of the first frame of the frame's demonstration.
      char_N: int32, index of the frame's character into guides_CxSxGxG.
      guide_N: int32, the frame's conditioning slot into guides_CxSxGxG (0 for whole-glyph
        models; the stroke clock's index, `calligrax.policy.strokes`, for stroke-guided ones).
      guides_CxSxGxG: conditioning images per character (`strokes.guide_images`), float32 in
        [0, 1], 1 = ink.
      along_CxSxGxG: where along its stroke each guide pixel is, KanjiVG units
        (`strokes.along_images`; zeros for models without `ModelConfig.glimpse_ahead`).
      progress_N: the progress along the frame's stroke, KanjiVG units
        (`strokes.track_progress` over the demonstration's measured tips; zeros likewise).
      paths_CxSxMx2, lengths_CxS: the strokes' paths and lengths per character
        (`strokes.stroke_paths`) for the aim of `ModelConfig.aim` models; None for others.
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
    norm: normalize.Normalization
    paths_CxSxMx2: jax.Array | None = None
    lengths_CxS: jax.Array | None = None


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
        (c, i, data_demo.demo_path(data.demos, c, i))
        for c in data.characters
        for i in range(data.per_character)
    ]


def ensure_demos(data: DataConfig, progress: bool = True) -> None:
    """Generates the missing demonstrations through the MJX engine (minutes on a CPU)."""
    missing = [p for _, _, p in demo_paths(data) if not p.is_file()]
    if not missing:
        return
    for char in data.characters:  # an unknown character fails before anything is generated
        glyphs.load_glyph(char)

    print(
        f"{len(missing)} of {len(demo_paths(data))} demonstrations missing in {data.demos}: "
        "generating them with the expert (a few minutes on a CPU)",
        flush=True,
    )
    generate.generate(
        data.characters, data.per_character, data.demos, progress=progress, noise=dart_noise(data)
    )


def dart_noise(data: DataConfig) -> dart.NoiseConfig:
    """The DART noise the config's demonstrations are made with."""
    return dart.NoiseConfig(
        drift_m=data.dart_noise_mm * 1e-3, hold_rate=data.dart_holds, start_scale=data.dart_start
    )


def check_noise(data: DataConfig, path: Path, demo: data_demo.Demo) -> None:
    """Refuses a demonstration made with other DART noise than the config asks for, or by
    another version of the feedback expert."""
    meta = generate.noise_meta(dart_noise(data))
    want, have = meta.get("dart_noise"), demo.extra.get("dart_noise")
    if have != want:
        raise ConfigError(
            f"{path}: made with DART noise {have or 'none'}, but the config asks for "
            f"{want or 'none'} (data.dart_noise_mm={data.dart_noise_mm:g}, "
            f"data.dart_holds={data.dart_holds:g}, data.dart_start={data.dart_start:g}): "
            "point data.demos at another folder"
        )
    if have is not None and demo.extra.get("feedback") != meta["feedback"]:
        raise ConfigError(
            f"{path}: its labels come from the feedback expert {demo.extra.get('feedback')}, "
            f"not today's {meta['feedback']}: regenerate the folder with "
            f"{regenerate_command(data)}"
        )


def regenerate_command(data: DataConfig) -> str:
    """The command that remakes the config's demonstrations in place."""
    noise = dart_noise(data)
    dart = (
        f" --noise {data.dart_noise_mm:g} --holds {data.dart_holds:g} --start {data.dart_start:g}"
        if noise.any
        else ""
    )
    return (
        f"python -m calligrax.demos --force --characters {data.characters} "
        f"--per-character {data.per_character}{dart} --out {data.demos}"
    )


def check_physics(data: DataConfig, path: Path, demo: data_demo.Demo, physics: str) -> None:
    """Refuses a demonstration recorded under other physics than the scene's (`physics`:
    `world.engine.physics_meta`)."""
    have = demo.extra.get("physics")
    if have != physics:
        raise ConfigError(
            f"{path}: recorded under the physics {have or '(unrecorded, older)'}, not the "
            f"scene's {physics}: regenerate the folder with {regenerate_command(data)}"
        )


def build_dataset(
    demos: Sequence[tuple[str, int, data_demo.Demo]],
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
    compressions: list[np.ndarray] = []
    clocks = []
    control_hz = None
    box = None
    start = 0
    for c, i, demo in demos:
        where = f"demonstration {i} of {c!r} ({data_demo.demo_path(cfg.data.demos, c, i)})"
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
            demo_box = data_demo.writing_box(demo)
        except RecordingError as e:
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
        compressions.append(demo.compression_T)
        try:
            targets.append(data_demo.expert_command(demo))
            pens.append(
                data_demo.expert_pen_down(demo)
                if cfg.model.pen_head
                else np.zeros(demo.steps, bool)
            )
            clock_flags = data_demo.clock_pen_down(demo) if cfg.model.pen_head else pens[-1]
        except RecordingError as e:
            raise ConfigError(f"{where}: {e}") from None
        steps = np.arange(demo.steps)
        if guided:
            # The stroke clock as the planner will hold it at each step (calligrax.policy.strokes).
            clock_T = strokes.count_strokes(clock_flags)
            clocks.append(clock_T)
            guide_ids.append(clock_T.index)
            times.append(strokes.clock_steps(clock_T, steps) / control_hz)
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
        compression_N=train_concat(compressions),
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
    pose_Nx7 = normalize.pose_in(norm, jnp.asarray(np.concatenate(poses)))
    paths_CxSxMx2 = lengths_CxS = None
    if cfg.model.glimpse_ahead > 0:
        along_CxSxGxG = np.stack([strokes.along_images(c, size, slots) for c in chars])
        paths = {c: strokes.stroke_paths(c, slots) for c in chars}
        if cfg.model.aim:
            paths_CxSxMx2 = jnp.asarray(np.stack([paths[c][0] for c in chars]))
            lengths_CxS = jnp.asarray(np.stack([paths[c][1] for c in chars]))
        # The progress as the planner will track it, from the same measured tips; all frames
        # at once (per demonstration, every new length would compile the ops anew).
        tip_uv_Nx2 = np.asarray(normalize.glyph_uv(norm, pose_Nx7))
        for k, r in enumerate(refs):
            tip_uv_Tx2 = tip_uv_Nx2[r.start : r.start + r.steps]
            progress[k] = strokes.track_progress(tip_uv_Tx2, pens[k], clocks[k], *paths[r.char])
    device = DeviceData(
        frames_NxHxWx3=jnp.asarray(np.concatenate(frames)),
        pose_Nx7=pose_Nx7,
        target_Nx7=normalize.pose_in(norm, jnp.asarray(np.concatenate(targets))),
        pen_down_N=jnp.asarray(np.concatenate(pens), jnp.float32),
        time_N=normalize.time_in(norm, np.concatenate(times)),
        start_N=jnp.asarray(np.concatenate(starts)),
        char_N=jnp.asarray(np.concatenate(char_ids)),
        guide_N=jnp.asarray(np.minimum(np.concatenate(guide_ids), slots - 1), jnp.int32),
        guides_CxSxGxG=jnp.asarray(guides_CxSxGxG),
        along_CxSxGxG=jnp.asarray(along_CxSxGxG),
        progress_N=jnp.asarray(np.concatenate(progress)),
        norm=norm,
        paths_CxSxMx2=paths_CxSxMx2,
        lengths_CxS=lengths_CxS,
    )
    return Dataset(
        device=device,
        train_idx_M=jnp.asarray(indices("train")),
        val_idx_V=indices("val"),
        demos=tuple(refs),
        norm=norm,
        control_hz=control_hz,
    )


def read_demos(cfg: TrainConfig, progress=True) -> list[tuple[str, int, data_demo.Demo]]:
    """Reads (generating first when missing) and checks the demonstrations of `cfg.data`:
    (character, index, demo) triples."""
    ensure_demos(cfg.data, progress)
    paths = demo_paths(cfg.data)
    bar = tqdm(paths, desc="reading demonstrations", unit="demo", disable=not progress, leave=False)
    demos = [(c, i, folders.read_checked(p)) for c, i, p in bar]
    physics = world_engine.physics_meta(scene.load_model())
    for (_, _, demo), (_, _, path) in zip(demos, paths):
        check_noise(cfg.data, path, demo)
        check_physics(cfg.data, path, demo, physics)
    return demos


def load_dataset(cfg: TrainConfig, norm: normalize.Normalization | None = None, progress=True):
    """The demonstrations of `cfg.data` (`read_demos`) -> `Dataset`."""
    return build_dataset(read_demos(cfg, progress), cfg, norm)


def gather_batch(data: DeviceData, t_B: jax.Array, window: int, ahead: float = 0.0) -> Batch:
    """The training windows ending at frames t_B (with targets t_B + 1), gathered on the device.

    Window slot j (oldest first) holds frame max(start, t - (W - 1) + j): before the
    demonstration's start the first frame repeats, as online (`calligrax.policy.model`).
    """
    offsets_W = jnp.arange(window, dtype=jnp.int32) - (window - 1)
    idx_BxW = jnp.maximum(t_B[:, None] + offsets_W, data.start_N[t_B][:, None])
    batch = Batch(
        image_BxTxHxWx3=normalize.image_in(data.frames_NxHxWx3[idx_BxW]),
        pose_BxTx7=data.pose_Nx7[idx_BxW],
        glyph_BxGxG=data.guides_CxSxGxG[data.char_N[t_B], data.guide_N[t_B]],
        time_BxT=data.time_N[idx_BxW],
        next_pose_Bx7=data.target_Nx7[t_B + 1],
        next_image_BxHxWx3=normalize.image_in(data.frames_NxHxWx3[t_B + 1]),
        next_pen_down_B=data.pen_down_N[t_B + 1],
    )
    return with_pen_inputs(data, batch, t_B, ahead)


def with_pen_inputs(data: DeviceData, batch: Batch, t_B: jax.Array, ahead: float = 0.0) -> Batch:
    """`batch` with the inputs that follow from its last pose: where the glimpse looks
    (recomputed after augmentation: a drifted pose sees the glyph shifted, as a closed loop
    that has drifted does), and what the glimpse samples: the
    stroke's next part from the demonstration's progress along it with `ahead` > 0
    (`ModelConfig.glimpse_ahead`, `strokes.ahead_window`), else the guide itself; and the
    aim (`strokes.aim`) where the data hold the strokes' paths (`ModelConfig.aim`)."""
    last_pose_Bx7 = batch.pose_BxTx7[:, -1]
    char_B, slot_B = data.char_N[t_B], data.guide_N[t_B]
    guide_BxGxG = data.guides_CxSxGxG[char_B, slot_B]
    glimpse_BxGxG = guide_BxGxG
    if ahead > 0:  # `ModelConfig.glimpse_ahead`: the stroke's next part from the progress
        glimpse_BxGxG = jax.vmap(strokes.ahead_window, in_axes=(0, 0, 0, None))(
            guide_BxGxG, data.along_CxSxGxG[char_B, slot_B], data.progress_N[t_B], ahead
        )
    aim_Bx3 = None
    if data.paths_CxSxMx2 is not None:
        aim_Bx3 = jax.vmap(strokes.aim)(
            data.paths_CxSxMx2[char_B, slot_B], data.lengths_CxS[char_B, slot_B],
            data.progress_N[t_B], normalize.glyph_uv(data.norm, last_pose_Bx7),
        )  # fmt: skip
    return dataclasses.replace(
        batch,
        pen_uv_Bx2=normalize.glimpse_uv(data.norm, last_pose_Bx7),
        glimpse_BxGxG=glimpse_BxGxG,
        aim_Bx3=aim_Bx3,
    )
