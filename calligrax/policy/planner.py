"""The learned policy as a closed-loop planner of the batched engine (`world.engine.Engine`).

The engine calls `planner(state, obs: engine.Observation) -> (target_pose_7, state)` for one
seed and vmaps it over the seeds. `make_planner` builds that function from trained parameters:

1. the observation is normalized as the training data were (`policy.normalize`), with the
   stroke clock's guide, time and glimpse for a stroke-guided policy (`policy.strokes`);
2. `model.policy_step` slides the new frame into the window and predicts the next pose and
   the pen head's logit (z = mu);
3. `rules.apply_rules` turns the prediction into the target the engine's IK tracks: the
   press, lift, turn and safety-box rules of `PlannerRules` (each in `docs/decisions.md`).

The planner is a `jax.tree_util.Partial` whose arguments are the parameters and the
normalization, so the engine traces them as inputs: one compilation serves every checkpoint of
one (config, rules) (docs/decisions.md#planner-arguments). The planner state holds only what
differs per seed (the window, the guides, the stroke clock, the progress, the last press
decision).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.errors import ConfigError
from calligrax.policy import model, nn, normalize, strokes
from calligrax.policy import rules as rules_mod
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Observation, WindowState
from calligrax.policy.rules import PlannerRules
from calligrax.world import engine, scene


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """The policy planner's state (one seed; `initial_state` gives it a leading axis B).

    Attributes:
      window: the online window of encoder means (`WindowState`).
      guides_SxGxG: the conditioning images of the character to write
        (`strokes.guide_images`), float32 in [0, 1], 1 = ink: the whole glyph (S = 1), or,
        with `ModelConfig.stroke_guide`, one per stroke and blanks after the last.
      clock: which stroke's turn it is (`strokes.StrokeClock`; only stroke-guided models
        read it).
      along_SxGxG, paths_SxMx2, lengths_S: where along its stroke each guide pixel is, the
        strokes' paths and lengths (`strokes.along_images`, `strokes.stroke_paths`; read by
        `ModelConfig.glimpse_ahead` models, zeros for others).
      progress: how far the pen has got along the clock's stroke, KanjiVG units
        (`strokes.advance_progress`).
      pen_down: bool, the planner's press decision of the last step (the pen flag the clock
        counts: the command that produced this step's frame).
      risen: bool, the pen has been `PlannerRules.rise_before_press` above the press height since its last
        lift (True at the start), so it may press.
      end_steps: int32, consecutive steps the pen has been pressed with the progress at its
        stroke's end (`PlannerRules.lift_at_end`; 0 while that rule is off).
      still_steps: int32, consecutive steps the pen has been pressed with the progress unmoved
        (`PlannerRules.lead_on`; 0 while that rule is off).
    """

    window: WindowState
    guides_SxGxG: jax.Array
    clock: strokes.StrokeClock
    along_SxGxG: jax.Array
    paths_SxMx2: jax.Array
    lengths_S: jax.Array
    progress: jax.Array
    pen_down: jax.Array
    risen: jax.Array
    end_steps: jax.Array
    still_steps: jax.Array


def guide_stack(model_cfg: ModelConfig, char: str, slots: int | None = None) -> tuple:
    """The conditioning of `char` for this policy: (guides_SxGxG, along_SxGxG, paths_SxMx2,
    lengths_S), float32, in `initial_state`'s order.

    guides_SxGxG: 1 = ink; row 0 is the character's top, column 0 its left
    (`glyphs.render_reference`). S is 1 (the whole glyph) or, for a stroke-guided model, the
    character's strokes + 1 blank, padded with blanks to `slots` where that is more; pad every
    character of one rollout batch to the same S so the engine compiles once. along_SxGxG, paths_SxMx2, lengths_S: the strokes for the progress of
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
    return guides, along, paths, lengths


def initial_state(
    model_cfg: ModelConfig,
    guides_BxSxGxG,
    along_BxSxGxG=None,
    paths_BxSxMx2=None,
    lengths_BxS=None,
) -> PlannerState:
    """The batched planner state at the start of an episode: empty windows and the guides.

    Args:
      model_cfg: the policy's config (window length, latent size, glyph size).
      guides_BxSxGxG: one guide stack per seed, float32 in [0, 1], 1 = ink (e.g. stacked
        `guide_stack(model_cfg, char)[0]`).
      along_BxSxGxG, paths_BxSxMx2, lengths_BxS: the strokes for the progress
        (`guide_stack(...)[1:]`); needed by `ModelConfig.glimpse_ahead` models, zeros when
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
        clock=batched(strokes.init_clock()),
        along_SxGxG=along,
        paths_SxMx2=paths,
        lengths_S=lengths,
        progress=jnp.zeros(b, jnp.float32),
        pen_down=jnp.zeros(b, bool),
        risen=jnp.ones(b, bool),
        end_steps=jnp.zeros(b, jnp.int32),
        still_steps=jnp.zeros(b, jnp.int32),
    )


def model_observation(
    norm: normalize.Normalization,
    obs: engine.Observation,
    guide_GxG: jax.Array,
    seconds: jax.Array,
    glimpse_GxG: jax.Array | None = None,
    aim_3: jax.Array | None = None,
) -> Observation:
    """The policy's input from one engine observation, normalized as the training data were.

    Args:
      norm: the policy's normalization.
      obs: the engine's observation (uint8 image, measured world pen pose, compression).
      guide_GxG: the conditioning image (the whole glyph, or the guide of the clock's stroke).
      seconds: the time the time input counts, s.
      glimpse_GxG: what the glimpse samples (`ModelConfig.glimpse_ahead` models).
      aim_3: where the stroke goes on from the tip (`ModelConfig.aim` models).
    """
    pose_n_7 = normalize.pose_in(norm, obs.pose_7)
    return Observation(
        image_HxWx3=normalize.image_in(obs.image_HxWx3),
        pose_7=pose_n_7,
        glyph_GxG=guide_GxG,
        time=normalize.time_in(norm, seconds),
        pen_uv_2=normalize.glimpse_uv(norm, pose_n_7),
        glimpse_GxG=glimpse_GxG,
        aim_3=aim_3,
    )


class StrokeView(NamedTuple):
    """What the policy is shown of its stroke at one step (`stroke_view`)."""

    guide_GxG: jax.Array
    glimpse_GxG: jax.Array
    progress: jax.Array
    aim_3: jax.Array | None = None


def stroke_view(
    model_cfg: ModelConfig,
    norm: normalize.Normalization,
    state: PlannerState,
    clock: strokes.StrokeClock,
    slot,
    obs: engine.Observation,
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
      `ModelConfig.glimpse_ahead`); the progress along the stroke after this step
      (`strokes.advance_progress`); with `ModelConfig.aim`, the aim from it (`strokes.aim`).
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
    aim_3 = None
    if model_cfg.aim:
        aim_3 = strokes.aim(state.paths_SxMx2[slot], state.lengths_S[slot], progress, uv_2)
    return StrokeView(guide, glimpse, progress, aim_3)


def lead_point(path_Mx2, length, progress, norm: normalize.Normalization) -> jax.Array:
    """`PlannerRules.lead_on`'s target: the world (x, y) of the stroke's point
    `rules.LEAD_AHEAD` past the progress, in the demonstrations' writing box, m."""
    # jnp.interp clamps too; clamping first keeps the compiled program, and so the measured
    # episodes, as they were (without it they differ at round-off).
    at = jnp.minimum(progress + rules_mod.LEAD_AHEAD, length)
    uv_2 = strokes.path_point(path_Mx2, length, at)
    return normalize.glyph_xy(norm, uv_2)


def stroke_start(path_Mx2, length, norm: normalize.Normalization) -> jax.Array:
    """`PlannerRules.approach`'s goal: the world (x, y) of the stroke's start, in the
    demonstrations' writing box, m."""
    return normalize.glyph_xy(norm, strokes.path_point(path_Mx2, length, 0.0))


def make_planner(
    params: nn.Params,
    model_cfg: ModelConfig,
    norm: normalize.Normalization,
    control_hz: float,
    paper_center_3=scene.PAPER_CENTER,
    rules: PlannerRules = PlannerRules(),
) -> jax.tree_util.Partial:
    """The policy as an engine planner (one seed; the engine vmaps it).

    Args:
      params: policy parameters (`model.init_policy` or a checkpoint), an argument of the
        returned Partial.
      model_cfg: their config; `image_size` must equal the engine's render height and width.
      norm: the normalization the policy was trained with (an argument, as params).
      control_hz: the engine's control rate, Hz (time = obs.step / control_hz seconds).
      paper_center_3: nominal centre of the paper's top surface, world m (the safety box).
      rules: the hand rules applied after the prediction (`rules.apply_rules`).

    Returns:
      planner(state: PlannerState, obs: engine.Observation) -> (target_pose_7, state): the world
      target pen pose (tip m, unit quaternion wxyz with w >= 0, translation clamped to
      `rules.safety_bounds` around paper_center_3, grown to contain the measured tip) and the state with
      the window advanced by one. Planners of equal (model_cfg, control_hz, paper_center_3,
      rules) share one function, so the engine compiles once for all of them.
    """
    if not control_hz > 0:
        raise ConfigError(f"control_hz={control_hz}: must be a positive rate in Hz")
    rules_mod.check_model(rules, model_cfg)
    center = tuple(float(x) for x in np.asarray(paper_center_3, np.float64))
    return jax.tree_util.Partial(
        _policy_fn(model_cfg, float(control_hz), center, rules), params, norm
    )


@functools.cache
def _policy_fn(model_cfg: ModelConfig, control_hz: float, paper_center: tuple, rules: PlannerRules):
    """`planner(params, norm, state, obs)` for one static configuration (cached: one function,
    so one compilation, per configuration)."""
    box = None
    if rules.safety_box:
        lo_3, hi_3 = rules_mod.safety_bounds(rules, np.asarray(paper_center), scene.PAPER_HALF)
        box = (np.asarray(lo_3, np.float32), np.asarray(hi_3, np.float32))
    size = model_cfg.image_size
    guided = model_cfg.stroke_guide

    def planner(
        params: nn.Params,
        norm: normalize.Normalization,
        state: PlannerState,
        obs: engine.Observation,
    ) -> tuple[jax.Array, PlannerState]:
        press = rules_mod.PressHeights.of(norm) if model_cfg.pen_head else None
        last_slot = state.guides_SxGxG.shape[0] - 1
        if obs.image_HxWx3.shape != (size, size, 3):
            raise ConfigError(
                f"camera image {obs.image_HxWx3.shape} does not match ModelConfig.image_size="
                f"{size}; render at RenderConfig(height={size}, width={size})"
            )
        # The stroke clock sees the press that produced this frame (calligrax.policy.strokes).
        clock = strokes.advance(state.clock, state.pen_down, obs.step)
        if guided:
            slot = jnp.minimum(clock.index, last_slot)
            steps = strokes.clock_steps(clock, obs.step)
        else:
            slot, steps = 0, obs.step
        seconds = steps.astype(jnp.float32) / control_hz
        view = stroke_view(model_cfg, norm, state, clock, slot, obs)
        model_obs = model_observation(
            norm,
            obs,
            view.guide_GxG,
            seconds,
            view.glimpse_GxG,
            view.aim_3,
        )
        pose_n_7, pen_logit, window = model.policy_step(params, model_cfg, state.window, model_obs)
        pred_7 = normalize.pose_out(norm, pose_n_7)
        # The clock's stroke (its length 0 in the blank slots after the last stroke).
        path, length = state.paths_SxMx2[slot], state.lengths_S[slot]
        end_steps = state.end_steps
        if rules.lift_at_end is not None:
            hold = rules.lift_at_end if rules.lift_until_turn else None
            end_steps = rules_mod.count_end_steps(
                end_steps, state.pen_down, view.progress, length, hold
            )
        still_steps, lead_xy_2 = state.still_steps, None
        if rules.lead_on is not None:
            # The progress before this step is that of the same stroke unless its turn began now.
            last = jnp.where(clock.start_step == obs.step, -1.0, state.progress)
            still_steps = rules_mod.count_still_steps(
                still_steps, state.pen_down, view.progress, last, length
            )
            lead_xy_2 = lead_point(path, length, view.progress, norm)
        approaching, start_xy_2 = None, None
        if rules.approach is not None:
            start_xy_2 = stroke_start(path, length, norm)
            due = (clock.up_steps >= rules.approach) & (obs.step >= rules_mod.APPROACH_FIRST)
            if rules.press_near_start:  # a press from the air farther off leads there first
                far = jnp.linalg.norm(start_xy_2 - obs.pose_7[:2]) > rules_mod.APPROACH_RADIUS
                due = due | ((pen_logit > 0) & ~jnp.asarray(state.pen_down, bool) & far)
            approaching = due & (clock.wrote == 0) & (length > 0)
        target_7, down, risen = rules_mod.apply_rules(
            rules, pred_7, pen_logit, obs.pose_7, state.pen_down, state.risen, press, box,
            obs.compression, end_steps, still_steps, lead_xy_2, approaching, start_xy_2,
        )  # fmt: skip
        return target_7, dataclasses.replace(
            state,
            window=window,
            clock=clock,
            pen_down=down,
            risen=risen,
            progress=view.progress,
            end_steps=end_steps,
            still_steps=still_steps,
        )

    return planner
