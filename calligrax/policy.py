"""The learned policy as a closed-loop planner of the batched engine (`calligrax.sim.Engine`).

The engine calls `planner(state, obs: sim.Observation) -> (target_pose_7, state)` for one seed
and vmaps it over the seeds. `make_planner` builds that function from trained parameters:

1. the observation is normalized the way the training data were (`calligrax.normalize`):
   uint8 image -> [0, 1]; measured world pen pose -> normalized translation + unit quaternion;
   time = obs.step / control_hz seconds -> the time input (a stroke-guided policy,
   `model.ModelConfig.stroke_guide`: the stroke clock's time, and the guide of the stroke
   the clock is on instead of the whole glyph);
2. `model.policy_step` slides the new frame into the window and predicts the next pose
   (evaluation mode, z = mu, quaternion with w >= 0);
3. the prediction goes back to world units (`normalize.pose_out`); with a pen head
   (`model.ModelConfig.pen_head`) the head decides contact: where its logit is > 0
   (p > 1/2) the target height is the demonstrations' press height `norm.press_z` (the
   policy decides *when* to press; the press itself is what the expert always did, its
   commanded depth, never deeper, descending at most `PRESS_STEP` a step),
   unless the height decoder asks to rise
   by more than `LIFT_RISE` this step: a lift. Elsewhere the target is raised to at least
   `LIFT_ABOVE_PRESS` above the press height (1.5 mm over the nominal paper: off the paper).
   Why the lift goes to the height decoder: a head that sees the pen pressed predicts
   "pressed" (it is right 95 % of the time), and alone it kept the pen down after the first
   stroke, dragging ink to the next one (measured); the height decoder does see the stroke
   end coming. After a lift the pen must rise `RISE_BEFORE_PRESS` above the press height
   before it may press again (the up target is held at least that high until it has):
   measured on あ (`experiments/diagnose_closed_loop.py`), a stroke-guided policy lifted
   from the end of one stroke only 1.7 mm and, skimming over the next stroke's ink 5 steps
   later, pressed there, 25 mm from that stroke's start; the expert lifts 12 mm between
   strokes, so a press that follows a lift always comes from above.
   Then the safety clamp below; that is the target the engine's IK tracks.

Parameters are closed over, not carried in the planner state: the engine vmaps the planner
over the state's leading (seed) axis, so parameters in the state would have to be tiled B
times and carried (and donated) through every chunk of the rollout. The state holds only what
differs per seed: the window (`model.WindowState`), the character's guide images and stroke
starts, the stroke clock (`calligrax.strokes`), the progress along the stroke and the last
press decision.

The engine caches its compiled functions per planner object (`Engine._compiled[planner]`), so
build ONE planner per (params, config) and reuse it for every rollout; a fresh
`make_planner(...)` per rollout would recompile the whole rollout each time.

Safety clamp
------------
The target translation is clipped to a box around the paper: x, y within the sheet
(`scene.PAPER_CENTER` +- `scene.PAPER_HALF`) plus a 2 cm margin, z in
[paper_z - 4 mm, paper_z + 60 mm], grown to contain the measured tip (the target may not leave
the box further than the pen already is). Why: a policy off its training distribution can
extrapolate its residual pose head step after step; without the clamp the IK would drive the
pen, and the arm behind it, through the paper and the table (MJX contact penetration and
solver blow-ups that no longer measure the policy) or out of the workspace. 4 mm below the
paper leaves room for the expert's press (1.5 mm, the paper contact is soft) and the paper's
height jitter; the xy margin covers the paper's 5 mm placement jitter and the lean. Growing
the box to the measured tip matters at the start: the home pose holds the tip about 28 cm
above the paper, and a fixed 60 mm ceiling would turn the first target into a 22 cm jump;
with it, the pen may descend from there but never climb above where it is.
A target with a non-finite component (a diverged network) is replaced by the measured pose,
i.e. the arm holds still, since IK cannot track NaN.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax import model, nn, normalize, scene, sim, strokes
from calligrax.errors import ConfigError

# Safety box around the paper (see the module docstring), m.
XY_MARGIN = 0.02
Z_BELOW = 0.004
Z_ABOVE = 0.06


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """The policy planner's state (one seed; `initial_state` gives it a leading axis B).

    Attributes:
      window: the online window of encoder means (`model.WindowState`).
      guides_SxGxG: the conditioning images of the character to write
        (`strokes.guide_images`), float32 in [0, 1], 1 = ink: the whole glyph (S = 1), or,
        with `ModelConfig.stroke_guide`, one per stroke and blanks after the last.
      starts_Sx2: where each guide's stroke starts over the glyph (`strokes.guide_starts`;
        read by `ModelConfig.stroke_start` models).
      clock: which stroke's turn it is (`strokes.StrokeClock`; only stroke-guided models
        read it).
      along_SxGxG, paths_SxMx2, lengths_S: where along its stroke each guide pixel is, the
        strokes' paths and lengths (`strokes.along_images`, `strokes.stroke_paths`; read by
        `ModelConfig.glimpse_ahead` models, zeros for others).
      progress: how far the pen has got along the clock's stroke, KanjiVG units
        (`strokes.advance_progress`).
      pen_down: bool, the planner's press decision of the last step (the pen flag the clock
        counts: the command that produced this step's frame).
      risen: bool, the pen has been `RISE_BEFORE_PRESS` above the press height since its last
        lift (True at the start), so it may press.
    """

    window: model.WindowState
    guides_SxGxG: jax.Array
    starts_Sx2: jax.Array
    clock: strokes.StrokeClock
    along_SxGxG: jax.Array
    paths_SxMx2: jax.Array
    lengths_S: jax.Array
    progress: jax.Array
    pen_down: jax.Array
    risen: jax.Array


LIFT_ABOVE_PRESS = 0.003
"""Where the pen head says "up", the target is at least this far above `press_z`, m."""
PRESS_STEP = 0.0015
"""The deepest a press goes in one control step, m (the expert's press: ~1.3 mm per step).
A one-step jump from the hover to the press depth overshoots into the soft paper and leaves
a blob twice the stroke's width (measured: it alone put the stray ink of a 一 over the limit)."""
RISE_BEFORE_PRESS = 0.006
"""After a lift, the measured tip must have been this far above `press_z` (m; 4.5 mm over the
nominal paper) before the pen may press again (see the module docstring)."""
MAX_TURN = float(np.radians(3.3))
"""The most the target orientation may differ from the measured one, rad (3.3 deg: the fastest
the nominal expert turns the pen in one control step; it smooths its lean over 0.12 s). Why: a
target that swung the pen's lean 6.8 deg in one step at あ's sharpest turn (make-train model)
whipped the wrist, and the arm's dynamics hopped the tip 4.8 mm off the paper mid-stroke,
although the IK solution held the tip exactly at the target height."""
LIFT_RISE = 0.0003
"""A predicted height this far above the measured one (m) is a lift, whatever the head says.
Pressed, the expert's command sits ~0.4 mm *below* the measured tip (the soft contact)."""


def guide_stack(model_cfg: model.ModelConfig, char: str, slots: int | None = None) -> tuple:
    """The conditioning of `char` for this policy: (guides_SxGxG, starts_Sx2, along_SxGxG,
    paths_SxMx2, lengths_S), float32, in `initial_state`'s order.

    guides_SxGxG: 1 = ink; row 0 is the character's top, column 0 its left
    (`glyphs.render_reference`). S is 1 (the whole glyph) or, for a stroke-guided model, the
    character's strokes + 1 blank, padded with blanks to `slots` where that is more; pad every
    character of one rollout batch to the same S so the engine compiles once. starts_Sx2:
    where each slot's stroke starts over the glyph (`strokes.guide_starts`; zeros for a
    whole-glyph model). along_SxGxG, paths_SxMx2, lengths_S: the strokes for the progress of
    a `ModelConfig.glimpse_ahead` model (`strokes.along_images`, `strokes.stroke_paths`), else
    zeros.

    Raises:
      UnknownCharacterError: `char` has no KanjiVG file.
    """
    guided = model_cfg.stroke_guide
    need = strokes.guide_slots([char], guided)
    slots = max(need, slots or 0) if guided else need
    guides = strokes.guide_images(char, model_cfg.glyph_size, guided, slots)
    if model_cfg.glimpse_ahead > 0:
        along = strokes.along_images(char, model_cfg.glyph_size, slots)
        paths, lengths = strokes.stroke_paths(char, slots)
    else:
        along = np.zeros_like(guides)
        paths = np.zeros((slots, strokes.PATH_POINTS, 2), np.float32)
        lengths = np.zeros(slots, np.float32)
    return guides, strokes.guide_starts(char, guided, slots), along, paths, lengths


def initial_state(
    model_cfg: model.ModelConfig,
    guides_BxSxGxG,
    starts_BxSx2=None,
    along_BxSxGxG=None,
    paths_BxSxMx2=None,
    lengths_BxS=None,
) -> PlannerState:
    """The batched planner state at the start of an episode: empty windows and the guides.

    Args:
      model_cfg: the policy's config (window length, latent size, glyph size).
      guides_BxSxGxG: one guide stack per seed, float32 in [0, 1], 1 = ink (e.g. stacked
        `guide_stack(model_cfg, char)[0]`).
      starts_BxSx2: where each guide's stroke starts (`guide_stack(...)[1]`); needed by
        `ModelConfig.stroke_start` models, zeros when None.
      along_BxSxGxG, paths_BxSxMx2, lengths_BxS: the strokes for the progress
        (`guide_stack(...)[2:]`); needed by `ModelConfig.glimpse_ahead` models, zeros when
        None.

    Returns:
      A `PlannerState` whose leaves have a leading axis B.
    """
    guides = jnp.asarray(guides_BxSxGxG, jnp.float32)
    g = model_cfg.glyph_size
    if guides.ndim != 4 or guides.shape[2:] != (g, g):
        raise ConfigError(
            f"guide images have shape {guides.shape}; the ModelConfig needs (B, S, {g}, {g})"
        )
    if not model_cfg.stroke_guide and guides.shape[1] != 1:
        raise ConfigError(f"a whole-glyph policy takes 1 guide per seed, not {guides.shape[1]}")
    b = guides.shape[0]
    if starts_BxSx2 is None:
        if model_cfg.stroke_start:
            raise ConfigError("a ModelConfig.stroke_start policy needs the strokes' starts")
        starts_BxSx2 = np.zeros((*guides.shape[:2], 2), np.float32)
    starts = jnp.asarray(starts_BxSx2, jnp.float32)
    if starts.shape != (*guides.shape[:2], 2):
        raise ConfigError(
            f"stroke starts have shape {starts.shape}: expected {guides.shape[:2]} + (2,)"
        )
    if along_BxSxGxG is None or paths_BxSxMx2 is None or lengths_BxS is None:
        if model_cfg.glimpse_ahead > 0:
            raise ConfigError("a ModelConfig.glimpse_ahead policy needs the strokes' paths")
        along_BxSxGxG = np.zeros(guides.shape, np.float32)
        paths_BxSxMx2 = np.zeros((*guides.shape[:2], strokes.PATH_POINTS, 2), np.float32)
        lengths_BxS = np.zeros(guides.shape[:2], np.float32)
    along = jnp.asarray(along_BxSxGxG, jnp.float32)
    paths = jnp.asarray(paths_BxSxMx2, jnp.float32)
    lengths = jnp.asarray(lengths_BxS, jnp.float32)
    if along.shape != guides.shape or paths.shape[:2] != guides.shape[:2]:
        raise ConfigError(
            f"stroke paths {paths.shape} and along images {along.shape} do not match the "
            f"guides {guides.shape}"
        )

    def batched(tree):
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (b, *x.shape)), tree)

    return PlannerState(
        window=batched(model.init_window_state(model_cfg)),
        guides_SxGxG=guides,
        starts_Sx2=starts,
        clock=batched(strokes.init_clock()),
        along_SxGxG=along,
        paths_SxMx2=paths,
        lengths_S=lengths,
        progress=jnp.zeros(b, jnp.float32),
        pen_down=jnp.zeros(b, bool),
        risen=jnp.ones(b, bool),
    )


def safety_bounds(
    paper_center_3=scene.PAPER_CENTER, paper_half: float = scene.PAPER_HALF
) -> tuple[np.ndarray, np.ndarray]:
    """(lo_3, hi_3): the box the target tip translation is clipped to, world frame, m."""
    c = np.asarray(paper_center_3, np.float64)
    half = paper_half + XY_MARGIN
    lo = np.array([c[0] - half, c[1] - half, c[2] - Z_BELOW], np.float32)
    hi = np.array([c[0] + half, c[1] + half, c[2] + Z_ABOVE], np.float32)
    return lo, hi


def model_observation(
    norm: normalize.Normalization,
    obs: sim.Observation,
    guide_GxG: jax.Array,
    start_2: jax.Array,
    seconds: jax.Array,
    glimpse_GxG: jax.Array | None = None,
) -> model.Observation:
    """The policy's input from one engine observation, normalized as the training data were.

    Args:
      norm: the policy's normalization.
      obs: the engine's observation (uint8 image, measured world pen pose).
      guide_GxG: the conditioning image (the whole glyph, or the guide of the clock's stroke).
      start_2: where that guide's stroke starts over the glyph (`strokes.guide_starts`).
      seconds: the time the time input counts, s.
      glimpse_GxG: what the glimpse samples (`ModelConfig.glimpse_ahead` models).
    """
    pose_n_7 = normalize.pose_in(norm, obs.pose_7)
    return model.Observation(
        image_HxWx3=normalize.image_in(obs.image_HxWx3),
        pose_7=pose_n_7,
        glyph_GxG=guide_GxG,
        time=normalize.time_in(norm, seconds),
        pen_uv_2=normalize.glimpse_uv(norm, pose_n_7),
        to_start_2=normalize.offset_to_uv(norm, pose_n_7, start_2),
        glimpse_GxG=glimpse_GxG,
    )


class StrokeView(NamedTuple):
    """What the policy is shown of its stroke at one step (`stroke_view`)."""

    guide_GxG: jax.Array
    glimpse_GxG: jax.Array
    progress: jax.Array


def stroke_view(
    model_cfg: model.ModelConfig,
    norm: normalize.Normalization,
    state: PlannerState,
    clock: strokes.StrokeClock,
    slot,
    obs: sim.Observation,
) -> StrokeView:
    """The guide of the clock's stroke and what the glimpse samples of it at this step.

    Args:
      model_cfg, norm: the policy's.
      state: the planner state before this step.
      clock: the clock after this step's flag (`strokes.advance(state.clock, state.pen_down,
        obs.step)`).
      slot: the guide slot of the clock's stroke.
      obs: this step's observation.

    Returns:
      the guide; the glimpse's image (the guide, or its next part with
      `ModelConfig.glimpse_ahead`); the progress along the stroke after this step (`strokes.advance_progress`).
    """
    guide = state.guides_SxGxG[slot]
    uv_2 = normalize.glyph_uv(norm, normalize.pose_in(norm, obs.pose_7))
    glimpse = guide
    progress = strokes.advance_progress(
        state.progress,
        clock,
        obs.step,
        uv_2,
        state.pen_down,
        state.paths_SxMx2[slot],
        state.lengths_S[slot],
    )
    if model_cfg.glimpse_ahead > 0:
        glimpse = strokes.ahead_window(
            guide, state.along_SxGxG[slot], progress, model_cfg.glimpse_ahead
        )
    return StrokeView(guide, glimpse, progress)


def limit_turn(from_4: jax.Array, to_4: jax.Array, max_angle: float) -> jax.Array:
    """The unit quaternion (w >= 0) from `from_4` towards `to_4`, turned at most `max_angle` rad.

    Normalized linear interpolation on the short arc: for the few degrees involved the angle it
    reaches is within 1e-4 of a slerp's (the angle is not linear in the blend weight only to
    third order). Both inputs are unit quaternions (w, x, y, z).
    """
    dot = jnp.sum(from_4 * to_4)
    to_4 = jnp.where(dot < 0, -to_4, to_4)  # q and -q are one rotation: take the short arc
    angle = 2.0 * jnp.arccos(jnp.clip(jnp.abs(dot), 0.0, 1.0))
    t = jnp.minimum(1.0, max_angle / jnp.maximum(angle, 1e-9))
    q = (1.0 - t) * from_4 + t * to_4
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def make_planner(
    params: nn.Params,
    model_cfg: model.ModelConfig,
    norm: normalize.Normalization,
    control_hz: float,
    paper_center_3=scene.PAPER_CENTER,
) -> Callable[[PlannerState, sim.Observation], tuple[jax.Array, PlannerState]]:
    """The policy as an engine planner (one seed; the engine vmaps it). Reuse the result.

    Args:
      params: policy parameters (`model.init_policy` or a checkpoint), closed over.
      model_cfg: their config; `image_size` must equal the engine's render height and width.
      norm: the normalization the policy was trained with.
      control_hz: the engine's control rate, Hz (time = obs.step / control_hz seconds).
      paper_center_3: nominal centre of the paper's top surface, world m (the safety box).

    Returns:
      planner(state: PlannerState, obs: sim.Observation) -> (target_pose_7, state): the world
      target pen pose (tip m, unit quaternion wxyz with w >= 0, translation clamped to
      `safety_bounds(paper_center_3)` grown to contain the measured tip) and the state with
      the window advanced by one.
    """
    if not control_hz > 0:
        raise ConfigError(f"control_hz={control_hz}: must be a positive rate in Hz")
    lo_3, hi_3 = (jnp.asarray(v) for v in safety_bounds(paper_center_3))
    press = model_cfg.pen_head and norm.press_z is not None
    size = model_cfg.image_size
    guided = model_cfg.stroke_guide

    def planner(state: PlannerState, obs: sim.Observation) -> tuple[jax.Array, PlannerState]:
        last_slot = state.guides_SxGxG.shape[0] - 1
        if obs.image_HxWx3.shape != (size, size, 3):
            raise ConfigError(
                f"camera image {obs.image_HxWx3.shape} does not match ModelConfig.image_size="
                f"{size}; render at RenderConfig(height={size}, width={size})"
            )
        # The stroke clock sees the press that produced this frame (calligrax.strokes).
        clock = strokes.advance(state.clock, state.pen_down, obs.step)
        if guided:
            slot = jnp.minimum(clock.index, last_slot)
            steps = strokes.clock_steps(clock, obs.step, model_cfg.stroke_time)
        else:
            slot, steps = 0, obs.step
        seconds = steps.astype(jnp.float32) / control_hz
        view = stroke_view(model_cfg, norm, state, clock, slot, obs)
        model_obs = model_observation(
            norm,
            obs,
            view.guide_GxG,
            state.starts_Sx2[slot],
            seconds,
            view.glimpse_GxG,
        )
        pose_n_7, pen_logit, window = model.policy_step(params, model_cfg, state.window, model_obs)
        pose_7 = normalize.pose_out(norm, pose_n_7)
        down = pen_logit > 0
        risen = state.risen
        if press:
            risen = risen | (obs.pose_7[2] > norm.press_z + RISE_BEFORE_PRESS)
            rising = pose_7[2] > obs.pose_7[2] + LIFT_RISE
            # A press continues, or begins from above (`RISE_BEFORE_PRESS`).
            down = (pen_logit > 0) & ~rising & (risen | state.pen_down)
            risen = risen & (down | ~state.pen_down)  # a lift: rise again before pressing
            floor = jnp.where(risen, LIFT_ABOVE_PRESS, RISE_BEFORE_PRESS + 0.001)
            z_up = jnp.maximum(pose_7[2], norm.press_z + floor)
            # The press goes to the press height, not below it (the height decoder's own press
            # went deeper, and ink grows with depth: measured, a five-character policy's 一 was
            # placed within 0.7 mm but inked too wide, stray 0.17), and descends at most
            # PRESS_STEP per step, as the expert's does.
            z_down = jnp.maximum(norm.press_z, obs.pose_7[2] - PRESS_STEP)
            pose_7 = pose_7.at[2].set(jnp.where(down, z_down, z_up))
        quat_4 = limit_turn(obs.pose_7[3:], pose_7[3:], MAX_TURN)
        tip_3 = obs.pose_7[:3]
        trans_3 = jnp.clip(pose_7[:3], jnp.minimum(lo_3, tip_3), jnp.maximum(hi_3, tip_3))
        target_7 = jnp.concatenate([trans_3, quat_4])
        target_7 = jnp.where(jnp.all(jnp.isfinite(target_7)), target_7, obs.pose_7)
        return target_7, dataclasses.replace(
            state,
            window=window,
            clock=clock,
            pen_down=down,
            risen=risen,
            progress=view.progress,
        )

    return planner
