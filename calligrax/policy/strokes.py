"""Which stroke the pen is on: the stroke clock and the images the policy is conditioned on.

A `ModelConfig.stroke_guide` policy is shown the one stroke it is writing or about to write
(`glyphs.render_stroke_guides`), and its time input counts from when that stroke's turn
began (docs/decisions.md#stroke-guide).

The count, the same in training and online
------------------------------------------
`advance` takes one pen flag a step: in training the expert's commanded pen-down flag of
frame t (`recordings.expert_pen_down`), online the planner's own press decision of the step
before (the command that produced frame t). A stroke's turn ends, and the next one's begins,
once the pen has been down for at least `INPUT_RULES.min_down_steps` steps in a row and then
up for `INPUT_RULES.up_steps` steps in a row. The two thresholds ignore a one-step flicker of
the pen head: a blip down while hovering must not count as a stroke written, a blip up inside a stroke must
not skip the rest of it. In the 100 default demonstrations every stroke is pressed for at
least 10 steps and the pen is up for at least 16 between two, so on the expert's flags the
count is exactly its stroke order (tested against the expert plan's stroke ids).

The window's older encoder means were computed, online, with the guide and time of their own
step, while a training window encodes every frame with its last frame's guide; the two
differ only in the W - 1 steps after a turn begins, with the pen in the air.

The guide stack of a character holds its S strokes and then blanks: index S (after the last
stroke: nothing left to write) and beyond are all zeros, so the policy learns to stay up.

The ahead window (`ahead_window`) of a `ModelConfig.glimpse_ahead` model shows the next part
of the stroke from the pen's progress along it (`advance_progress`); at the stroke's start that
is its head. An `ModelConfig.aim` model is also told where the stroke goes on from the tip
(`aim`): the offset to the point at the progress, which before the stroke is begun is its start.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.errors import ConfigError
from calligrax.policy.rules import INPUT_RULES
from calligrax.task import glyphs

GUIDE_FADE = 0.5
"""A guide's ink goes from 1 at the stroke's start to 1 - GUIDE_FADE at its end."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StrokeClock:
    """Where the writing is (int32 scalars; leading axes when batched).

    Attributes:
      index: the stroke being written or approached, from 0 (== S after the last stroke).
      start_step: the step at which this stroke's turn began (0 for the first stroke).
      down_steps: consecutive pressed steps up to now.
      up_steps: consecutive lifted steps up to now.
      wrote: 1 once this stroke has been pressed for `INPUT_RULES.min_down_steps` steps in a row.
    """

    index: jax.Array
    start_step: jax.Array
    down_steps: jax.Array
    up_steps: jax.Array
    wrote: jax.Array


def init_clock() -> StrokeClock:
    """The clock at the start of an episode: stroke 0, from step 0, pen up."""
    zero = jnp.zeros((), jnp.int32)
    return StrokeClock(zero, zero, zero, zero, zero)


def advance(clock: StrokeClock, pen_down: jax.Array, step: jax.Array) -> StrokeClock:
    """The clock after seeing the pen flag of control step `step` (see the module docstring).

    Args:
      clock: the clock after step - 1.
      pen_down: bool scalar, the pen is pressed at this step.
      step: int scalar, this step's index (where a new stroke's turn starts).
    """
    down = jnp.asarray(pen_down, bool)
    down_steps = jnp.where(down, clock.down_steps + 1, 0)
    up_steps = jnp.where(down, 0, clock.up_steps + 1)
    wrote = jnp.where(down_steps >= INPUT_RULES.min_down_steps, 1, clock.wrote)
    turn = (wrote == 1) & (up_steps >= INPUT_RULES.up_steps)
    return StrokeClock(
        index=clock.index + turn.astype(jnp.int32),
        start_step=jnp.where(turn, jnp.asarray(step, jnp.int32), clock.start_step),
        down_steps=down_steps.astype(jnp.int32),
        up_steps=up_steps.astype(jnp.int32),
        wrote=jnp.where(turn, 0, wrote).astype(jnp.int32),
    )


def clock_steps(clock: StrokeClock, step):
    """The time input of a stroke-guided policy at `step`: control steps since the turn began."""
    return step - clock.start_step


PAD_STEPS = 128
"""`count_strokes` and `track_progress` pad an episode to a multiple of this many steps before
their jitted scans, so that demonstrations of many lengths share a few compilations; the scans
are causal, so the padding changes no step before it."""


def _pad_T(x: np.ndarray, value=None) -> np.ndarray:
    """x padded along its first axis to a multiple of `PAD_STEPS`: with `value`, else its last row."""
    pad = -len(x) % PAD_STEPS
    if not pad or not len(x):
        return x
    widths = [(0, pad)] + [(0, 0)] * (x.ndim - 1)
    if value is None:
        return np.pad(x, widths, mode="edge")
    return np.pad(x, widths, constant_values=value)


@jax.jit
def _count(pen_down_T: jax.Array) -> StrokeClock:
    def body(clock, xs):
        down, step = xs
        clock = advance(clock, down, step)
        return clock, clock

    steps_T = jnp.arange(pen_down_T.shape[0], dtype=jnp.int32)
    return jax.lax.scan(body, init_clock(), (pen_down_T, steps_T))[1]


def count_strokes(pen_down_T) -> StrokeClock:
    """The clock over a recorded episode: a `StrokeClock` of (T,) int32 NumPy arrays.

    Entry t is the clock after frame t's flag, what the planner holds when it acts at step t
    (`calligrax.policy.planner`).
    """
    flags = np.asarray(pen_down_T, bool)
    if flags.ndim != 1:
        raise ConfigError(f"pen_down_T has shape {flags.shape}: expected (T,)")
    if flags.size == 0:
        return jax.tree.map(lambda _: np.zeros(0, np.int32), init_clock())
    clock = _count(jnp.asarray(_pad_T(flags, False)))
    return jax.tree.map(lambda x: np.asarray(x)[: flags.size], clock)


def guide_slots(chars, stroke_guide: bool) -> int:
    """S: guide images per character for `chars`: the most strokes + 1 blank, or 1 (glyph)."""
    if not stroke_guide:
        return 1
    return 1 + max(glyphs.load_glyph(c).num_strokes for c in chars)


def _check_whole_glyph(slots: int) -> None:
    if slots != 1:
        raise ConfigError(f"a whole-glyph conditioning has 1 slot, not {slots}")


def _check_slots(glyph: glyphs.Glyph, slots: int) -> None:
    if slots < glyph.num_strokes + 1:
        raise ConfigError(
            f"{glyph.char!r} has {glyph.num_strokes} strokes: its guides need >= "
            f"{glyph.num_strokes + 1} slots, not {slots}"
        )


def guide_images(char: str, size: int, stroke_guide: bool, slots: int) -> np.ndarray:
    """The conditioning images of `char`: (slots, size, size) float32 in [0, 1], 1 = ink.

    stroke_guide False: slot 0 is the whole reference glyph (`glyphs.render_reference`), the
    paper-style conditioning, and `slots` must be 1. True: slot i is stroke i's guide
    (`glyphs.render_stroke_guides`), the slots after the last stroke are blank.

    Raises:
      UnknownCharacterError: `char` has no KanjiVG file.
      ConfigError: fewer slots than the character's strokes + 1.
    """
    glyph = glyphs.load_glyph(char)
    if not stroke_guide:
        _check_whole_glyph(slots)
        image = glyphs.render_reference(glyph, size_px=size)
        return (1.0 - image.astype(np.float32) / 255.0)[None].astype(np.float32)
    _check_slots(glyph, slots)
    out = np.zeros((slots, size, size), np.float32)
    out[: glyph.num_strokes] = glyphs.render_stroke_guides(glyph, size, fade=GUIDE_FADE)
    return out


# --------------------------------------------------------------------------------------------
# Progress along the stroke (`ModelConfig.glimpse_ahead`).

PATH_POINTS = 256
"""M: points of a stroke's path in `stroke_paths` (0.8 KanjiVG units apart on あ's longest)."""


def stroke_paths(char: str, slots: int) -> tuple[np.ndarray, np.ndarray]:
    """The strokes' centrelines for the progress: (paths_SxMx2, lengths_S), float32.

    paths_SxMx2: M = `PATH_POINTS` points of each stroke, evenly spaced by arc length from its
    start, in (u, v) fractions of the glyph (the `normalize.glyph_uv` convention); lengths_S:
    the strokes' arc lengths, KanjiVG units. The slots after the last stroke are zeros.

    Raises:
      UnknownCharacterError: `char` has no KanjiVG file.
      ConfigError: fewer slots than the character's strokes + 1.
    """
    glyph = glyphs.load_glyph(char)
    _check_slots(glyph, slots)
    paths = np.zeros((slots, PATH_POINTS, 2), np.float32)
    lengths = np.zeros(slots, np.float32)
    for i, stroke in enumerate(glyph.strokes):
        pts = stroke.points_Nx2  # evenly spaced by arc length
        at = np.linspace(0.0, len(pts) - 1.0, PATH_POINTS)
        paths[i] = np.stack([np.interp(at, np.arange(len(pts)), pts[:, k]) for k in (0, 1)], 1)
        lengths[i] = stroke.length
    paths /= np.float32(glyphs.KANJIVG_SIZE)
    return paths, lengths


def along_images(char: str, size: int, slots: int) -> np.ndarray:
    """Where along its stroke each guide pixel is (`glyphs.stroke_along`): (slots, size, size)
    float32 KanjiVG units beside `guide_images(char, size, True, slots)`; blank slots 0."""
    glyph = glyphs.load_glyph(char)
    _check_slots(glyph, slots)
    out = np.zeros((slots, size, size), np.float32)
    out[: glyph.num_strokes] = glyphs.stroke_along(glyph, size)
    return out


def advance_progress(progress, clock: StrokeClock, step, tip_uv_2, pressed, path_Mx2, length):
    """The progress along the clock's stroke after one step, KanjiVG units (scalar).

    0 when the stroke's turn begins at `step`; then each pressed step moves it to the arc
    length of the path point nearest the tip among those within `INPUT_RULES.progress_reach` of the tip
    and between the progress and `INPUT_RULES.progress_step` ahead of it, if there is one; it never goes
    back. The same function runs over a demonstration in training (`track_progress`) and in
    the planner, so the two agree step for step.

    Args:
      progress: the progress after step - 1.
      clock: the stroke clock after this step's flag (`advance`).
      step: this step's index.
      tip_uv_2: where the measured tip is over the glyph (`normalize.glyph_uv`).
      pressed: bool, this step's flag (the press that produced the frame).
      path_Mx2, length: the clock's stroke (`stroke_paths`).
    """
    progress = jnp.where(clock.start_step == step, 0.0, progress)
    arc_M = jnp.linspace(0.0, 1.0, path_Mx2.shape[0]) * length
    d2_M = jnp.sum(((path_Mx2 - tip_uv_2) * glyphs.KANJIVG_SIZE) ** 2, axis=-1)
    near_M = (
        (d2_M <= INPUT_RULES.progress_reach**2)
        & (arc_M >= progress)
        & (arc_M <= progress + INPUT_RULES.progress_step)
    )
    best = jnp.argmin(jnp.where(near_M, d2_M, jnp.inf))
    moved = jnp.asarray(pressed, bool) & jnp.any(near_M)
    return jnp.where(moved, jnp.maximum(progress, arc_M[best]), progress).astype(jnp.float32)


@jax.jit
def _track(tip_uv_Tx2, pressed_T, clock_T, paths_SxMx2, lengths_S):
    def body(progress, xs):
        tip, pressed, clock, step = xs
        slot = jnp.minimum(clock.index, paths_SxMx2.shape[0] - 1)
        progress = advance_progress(
            progress, clock, step, tip, pressed, paths_SxMx2[slot], lengths_S[slot]
        )
        return progress, progress

    steps_T = jnp.arange(tip_uv_Tx2.shape[0], dtype=jnp.int32)
    xs = (tip_uv_Tx2, pressed_T, clock_T, steps_T)
    return jax.lax.scan(body, jnp.zeros((), jnp.float32), xs)[1]


def track_progress(tip_uv_Tx2, pressed_T, clock_T: StrokeClock, paths_SxMx2, lengths_S):
    """The progress over a recorded episode (`advance_progress` at every frame): (T,) float32.

    Args:
      tip_uv_Tx2: the measured tips over the glyph.
      pressed_T: the frames' flags (those `count_strokes` counted into clock_T).
      clock_T: `count_strokes(pressed_T)`.
      paths_SxMx2, lengths_S: the character's strokes (`stroke_paths`).
    """
    tip_uv_Tx2 = np.asarray(tip_uv_Tx2, np.float32)
    progress_T = _track(
        jnp.asarray(_pad_T(tip_uv_Tx2)),
        jnp.asarray(_pad_T(np.asarray(pressed_T, bool), False)),
        jax.tree.map(lambda x: jnp.asarray(_pad_T(np.asarray(x))), clock_T),
        jnp.asarray(paths_SxMx2),
        jnp.asarray(lengths_S),
    )
    return np.asarray(progress_T)[: len(tip_uv_Tx2)]


AIM_SCALE = 4.0
"""`aim`'s offset is in quarters of the glyph's side (about 25 mm each)."""


def path_point(path_Mx2, length, at):
    """The stroke's glyph (u, v) at arc length `at`, KanjiVG units (clamped to the path's
    ends; its points by arc length, as `advance_progress` has them): (2,) float32."""
    arc_M = jnp.linspace(0.0, 1.0, path_Mx2.shape[0]) * jnp.maximum(length, 1e-6)
    return jnp.stack([jnp.interp(at, arc_M, path_Mx2[:, k]) for k in (0, 1)])


def aim(path_Mx2, length, progress, tip_uv_2):
    """Where the clock's stroke goes on from the tip (`ModelConfig.aim`): (3,) float32,
    `AIM_SCALE` x (the stroke's point at the progress, its start before it is begun, minus
    the tip) in glyph (u, v), then 1; zeros for the blank slots after the last stroke.

    Args:
      path_Mx2, length: the clock's stroke (`stroke_paths`).
      progress: the progress along it, KanjiVG units (`advance_progress`).
      tip_uv_2: where the tip is over the glyph (`normalize.glyph_uv`).
    """
    point_2 = path_point(path_Mx2, length, progress)
    has = length > 0
    offset_2 = jnp.where(has, AIM_SCALE * (point_2 - tip_uv_2), 0.0)
    return jnp.concatenate([offset_2, has[None].astype(offset_2.dtype)]).astype(jnp.float32)


def ahead_window(guide_GxG, along_GxG, progress, ahead: float):
    """The guide cut to the stroke's next `ahead` KanjiVG units from the progress (and
    `INPUT_RULES.ahead_behind` behind it): what a `ModelConfig.glimpse_ahead` model's glimpse samples."""
    keep = (along_GxG >= progress - INPUT_RULES.ahead_behind) & (along_GxG <= progress + ahead)
    return guide_GxG * keep.astype(guide_GxG.dtype)
