"""The planner's hand rules as data: what is decided by hand rather than learned.

`PlannerRules` are the output rules, applied by `apply_rules` after the network's prediction
(one pure function); `PlannerRules.none()` switches every one off, for the learned policy
alone. They are a config section (`TrainConfig.rules`; `EvalConfig.rules` over the
checkpoint's), set as any other: `rules.max_turn_deg=5`, `rules.press_step=none`, or the
presets `rules=none` and `rules=default` (`calligrax.config`). `InputRules` shape what the
network is shown (the glimpse's height cut-off, the stroke clock, the progress along the
stroke); training builds its windows with the same ones, so they are fixed by the
checkpoint, not overridden at evaluation. Why each rule exists and what it was measured to do:
`docs/decisions.md`, the anchor named in each field's comment.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.task import press as task_press


@dataclasses.dataclass(frozen=True)
class PlannerRules:
    """The output rules of the planner (m, deg; None switches a rule off).

    Attributes:
      press: where the pen head says "down" the target height presses by feel to the
        demonstrations' compression, `norm.press_compression` (`task.press.press_height`);
        off: the pose decoder's own height (#press-by-feel).
      press_step: a press that does not touch the paper yet goes this far below the
        measured tip in one control step, m (#press-step); off: the holder's travel, 6 mm.
      lift_rise: a predicted height this far above the measured one is a lift, whatever the
        pen head says, m (#lift-rise).
      lift_above_press: where the pen head says "up" the target is at least this far above
        the press height, m (#lift-above-press); off by default, the DAgger policy lifts by
        itself.
      rise_before_press: after a lift the measured tip must have been this far above the press
        height before the pen may press again, m; until then the up target is held
        `rise_margin` higher (#rise-before-press); off by default, as lift_above_press.
      rise_margin: see rise_before_press, m.
      max_turn_deg: the target orientation differs from the measured one by at most this much
        per control step, deg (#turn-limit).
      lift_at_end: a pen pressed this many consecutive steps at its stroke's end (the
        progress within `END_MARGIN` of the stroke's length) lifts: "up", the target at least
        `END_LIFT` above the press height (#lift-at-end); only a policy that tracks the
        progress (`ModelConfig.glimpse_ahead` > 0) with a pen head can have it.
      lift_until_turn: lift_at_end's lift is held, pressed or not, until the clock turns to
        the next stroke (#approach); nothing without lift_at_end.
      lead_on: a pen pressed this many consecutive steps with its progress unmoved, short of
        its stroke's end, is led on: the target's x and y are the stroke's point `LEAD_AHEAD`
        past the progress (#lead-on); needs the progress, as lift_at_end.
      approach: a pen up this many consecutive steps (and at step `APPROACH_FIRST` or later)
        with a stroke due and not yet begun is led to that stroke's start: the target's x and
        y at most `APPROACH_STEP` a step from the measured tip towards it, the height at most
        `APPROACH_HOVER` above the press height, and no press farther than `APPROACH_RADIUS`
        from it (#approach); needs the stroke paths, as lift_at_end.
      approach_glide: the approach's height cap is the hover plus the distance still to go,
        a 45-degree glide (#approach); nothing without approach.
      press_near_start: a press the pen head begins in the air farther than `APPROACH_RADIUS`
        from a stroke not yet begun is the approach too, at any step: led to the start first
        (#approach); nothing without approach.
      safety_box: clip the target tip to a box around the paper grown to contain the measured
        tip (#safety-box).
      xy_margin, z_below, z_above: the box: the sheet plus xy_margin in x and y, from z_below
        under to z_above over the paper's top, m.
    """

    press: bool = True
    press_step: float | None = 0.0015
    lift_rise: float | None = 0.0003
    lift_above_press: float | None = None  # plain cloning's 0.003 (configs/plain.json)
    rise_before_press: float | None = None  # plain cloning's 0.006 (configs/plain.json)
    rise_margin: float = 0.001
    max_turn_deg: float | None = 3.3
    lift_at_end: int | None = 20
    lead_on: int | None = 10
    approach: int | None = 15
    lift_until_turn: bool = True
    approach_glide: bool = True
    press_near_start: bool = True
    safety_box: bool = True
    xy_margin: float = 0.02
    z_below: float = 0.004
    z_above: float = 0.06

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or value is None:
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(
                    f"PlannerRules.{f.name}={value!r}: must be a finite number >= 0"
                    + (" or none (off)" if f.type.endswith("None") else "")
                )

    @classmethod
    def none(cls) -> PlannerRules:
        """Every output rule off: the network's prediction is the target as it is."""
        return cls(
            press=False,
            press_step=None,
            lift_rise=None,
            lift_above_press=None,
            rise_before_press=None,
            max_turn_deg=None,
            lift_at_end=None,
            lead_on=None,
            approach=None,
            safety_box=False,
        )

    @classmethod
    def presets(cls) -> dict[str, PlannerRules]:
        """The rule sets `rules=NAME` names (`calligrax.config`): the defaults and every rule off."""
        return {"default": cls(), "none": cls.none()}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class InputRules:
    """The hand rules that shape the network's inputs, in training and in the planner alike.

    Attributes:
      glimpse_max_height: above `press_z` + this the glimpse sees nothing, m
        (#glimpse-max-height).
      min_down_steps: consecutive pressed steps before a press counts as writing the stroke
        (#stroke-guide).
      up_steps: consecutive lifted steps after writing before the next stroke's turn begins.
      progress_reach: a pressed tip moves the progress only from path points this near,
        KanjiVG units (#glimpse-ahead).
      progress_step: ...and at most this far ahead of the progress so far, KanjiVG units a step.
      ahead_behind: the ahead window keeps this much of the stroke behind the progress,
        KanjiVG units.
    """

    glimpse_max_height: float = 0.02
    min_down_steps: int = 3
    up_steps: int = 3
    progress_reach: float = 6.0
    progress_step: float = 6.0
    ahead_behind: float = 1.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


INPUT_RULES = InputRules()
"""The input rules every policy is trained and run with."""

END_MARGIN = 1.0
"""`PlannerRules.lift_at_end`: a progress this near the stroke's length is at its end, KanjiVG
units."""
END_LIFT = 0.003
"""`PlannerRules.lift_at_end`: the lift's target is at least this far above the press height, m."""
LEAD_AHEAD = 3.0
"""`PlannerRules.lead_on`: a stalled pen is led to the stroke's point this far past its
progress, KanjiVG units (about one control step of the demonstrations' writing)."""
APPROACH_STEP = 0.003
"""`PlannerRules.approach`: the most the target moves from the measured tip a step, m (60 mm/s)."""
APPROACH_HOVER = 0.002
"""`PlannerRules.approach`: the target's height is at most this far above the press height, m."""
APPROACH_RADIUS = 0.0015
"""`PlannerRules.approach`: no press farther than this from the due stroke's start, m."""
APPROACH_FIRST = 120
"""`PlannerRules.approach`: not before this control step (the demonstrations' first press comes
from their home pose by step 111)."""


def check_model(rules: PlannerRules, model_cfg) -> None:
    """Raises ConfigError where `rules` need what the `ModelConfig` does not predict."""
    tracks = model_cfg.glimpse_ahead > 0 and model_cfg.pen_head
    if rules.lift_at_end is not None and not tracks:
        raise ConfigError(
            f"rules.lift_at_end={rules.lift_at_end} lifts a pen head's press where the progress "
            "along the stroke ends, which only a policy with model.glimpse_ahead > 0 and "
            "model.pen_head tracks: set rules.lift_at_end=none"
        )
    if rules.approach is not None and not tracks:
        raise ConfigError(
            f"rules.approach={rules.approach} leads a pen to its due stroke's start, which only "
            "a policy with model.glimpse_ahead > 0 and model.pen_head knows: set "
            "rules.approach=none"
        )
    if rules.lead_on is not None and not tracks:
        raise ConfigError(
            f"rules.lead_on={rules.lead_on} leads a pressed pen on along its stroke's progress, "
            "which only a policy with model.glimpse_ahead > 0 and model.pen_head tracks: set "
            "rules.lead_on=none"
        )


def safety_bounds(rules: PlannerRules, paper_center_3, paper_half: float):
    """(lo_3, hi_3): the box the target tip translation is clipped to, world frame, m."""
    c = np.asarray(paper_center_3, np.float64)
    half = paper_half + rules.xy_margin
    lo = np.array([c[0] - half, c[1] - half, c[2] - rules.z_below], np.float32)
    hi = np.array([c[0] + half, c[1] + half, c[2] + rules.z_above], np.float32)
    return lo, hi


class PressHeights(NamedTuple):
    """What the press rules know of the demonstrations' presses (`Normalization` fields)."""

    z: float  # mean commanded height of the pressed steps, world m
    compression: float  # mean measured compression of the pressed steps, m

    @classmethod
    def of(cls, norm) -> PressHeights | None:
        """From a `normalize.Normalization` (None where it knows no press)."""
        if norm.press_z is None or norm.press_compression is None:
            return None
        return cls(float(norm.press_z), float(norm.press_compression))


def count_end_steps(end_steps, pen_down, progress, length, hold=None):
    """`PlannerRules.lift_at_end`'s count after one step: one more where the pen is pressed
    (`pen_down`, the flag that produced this frame) with the progress within `END_MARGIN` of
    the stroke's length, else 0; with `hold` (the rule's N, `lift_until_turn`) a count that
    reached it goes on while the pen is up at the end, until the clock turns to the next
    stroke."""
    at_end = progress >= length - END_MARGIN
    go = jnp.asarray(pen_down, bool)
    if hold is not None:
        go = go | (end_steps >= hold)
    return jnp.where(go & at_end, end_steps + 1, 0).astype(jnp.int32)


def count_still_steps(still_steps, pen_down, progress, last_progress, length):
    """`PlannerRules.lead_on`'s count after one step: one more where the pen is pressed
    (`pen_down`, the flag that produced this frame) with the progress where it was and short of
    the stroke's end (`END_MARGIN`), else 0."""
    still = (progress == last_progress) & (progress < length - END_MARGIN)
    return jnp.where(jnp.asarray(pen_down, bool) & still, still_steps + 1, 0).astype(jnp.int32)


class RuledTarget(NamedTuple):
    """What `apply_rules` returns."""

    target_7: jax.Array
    pen_down: jax.Array
    risen: jax.Array


def apply_rules(
    rules: PlannerRules,
    pred_7: jax.Array,
    pen_logit: jax.Array,
    tip_7: jax.Array,
    was_down: jax.Array,
    risen: jax.Array,
    press: PressHeights | None,
    box: tuple[jax.Array, jax.Array] | None,
    compression: jax.Array | None = None,
    end_steps: jax.Array | None = None,
    still_steps: jax.Array | None = None,
    lead_xy_2: jax.Array | None = None,
    approaching: jax.Array | None = None,
    start_xy_2: jax.Array | None = None,
) -> RuledTarget:
    """The target pen pose from the network's prediction and the measured pose (one seed).

    Args:
      rules: the output rules.
      pred_7: the predicted next world pen pose (m, unit quaternion wxyz, w >= 0).
      pen_logit: the pen head's logit (p > 1/2: "down").
      tip_7: the measured world pen pose.
      was_down: bool, the last step's press decision.
      risen: bool, the tip has been `rise_before_press` above the press height since its
        last lift (True at the start).
      press: the demonstrations' press height and compression (None: no pen head; no press
        rules).
      box: the safety box (`safety_bounds`), or None.
      compression: the measured compression, m (needed with `rules.press`).
      end_steps: consecutive pressed steps at the stroke's end before this one (needed with
        `rules.lift_at_end`).
      still_steps, lead_xy_2: consecutive pressed steps with the progress unmoved
        (`count_still_steps`) and where the pen is led then (`planner.lead_point`); needed with
        `rules.lead_on`.
      approaching, start_xy_2: bool, the pen has been up `rules.approach` steps with a stroke
        due and not begun, and that stroke's start, world m (`planner.stroke_start`); needed
        with `rules.approach`.

    Returns:
      The target (a non-finite one replaced by the measured pose: the arm holds still), the
      press decision and `risen` after this step.
    """
    pose_7 = pred_7
    down = pen_logit > 0
    if rules.lead_on is not None and press is not None:
        if still_steps is None or lead_xy_2 is None:
            raise ConfigError("the lead on a stalled pen follows the progress: pass still_steps")
        led = (still_steps >= rules.lead_on) & jnp.asarray(was_down, bool) & down
        pose_7 = pose_7.at[:2].set(jnp.where(led, lead_xy_2, pose_7[:2]))
    if rules.approach is not None and press is not None:
        if approaching is None or start_xy_2 is None:
            raise ConfigError("the approach goes to the due stroke's start: pass start_xy_2")
        to_2 = start_xy_2 - tip_7[:2]
        dist = jnp.linalg.norm(to_2)
        xy_2 = tip_7[:2] + to_2 * jnp.minimum(1.0, APPROACH_STEP / jnp.maximum(dist, 1e-9))
        # The glide: the height over the press height at most the hover plus the distance
        # still to go after this step, so a raised sheet is not brushed (#approach).
        cap = press.z + APPROACH_HOVER
        if rules.approach_glide:
            cap = cap + jnp.maximum(dist - APPROACH_STEP, 0.0)
        z = jnp.maximum(jnp.minimum(pose_7[2], cap), tip_7[2] - APPROACH_STEP)
        pose_7 = pose_7.at[:3].set(jnp.where(approaching, jnp.append(xy_2, z), pose_7[:3]))
        down = down & ~(approaching & (dist > APPROACH_RADIUS))
    if press is not None:
        press_z = press.z
        if rules.rise_before_press is not None:
            risen = risen | (tip_7[2] > press_z + rules.rise_before_press)
        if rules.lift_rise is not None:
            down = down & ~(pose_7[2] > tip_7[2] + rules.lift_rise)
        ended = None
        if rules.lift_at_end is not None:
            if end_steps is None:
                raise ConfigError("the lift at the stroke's end counts steps: pass end_steps")
            ended = end_steps >= rules.lift_at_end
            down = down & ~ended
        if rules.rise_before_press is not None:
            down = down & (risen | was_down)  # a press continues, or begins from above
            risen = risen & (down | ~was_down)  # a lift: rise again before pressing
        if rules.press:
            z_up = pose_7[2]
            if rules.rise_before_press is not None:
                held = rules.rise_before_press + rules.rise_margin
                above = -jnp.inf if rules.lift_above_press is None else rules.lift_above_press
                z_up = jnp.maximum(z_up, press_z + jnp.where(risen, above, held))
            elif rules.lift_above_press is not None:
                z_up = jnp.maximum(z_up, press_z + rules.lift_above_press)
            if ended is not None:
                z_up = jnp.where(ended, jnp.maximum(z_up, press_z + END_LIFT), z_up)
            if compression is None:
                raise ConfigError("the press rule presses by feel: pass the measured compression")
            # Until it touches, a press goes down press_step below the measured tip a step (off:
            # the holder's travel, 6 mm).
            step = min(0.0059, max(rules.press_step or 0.0059, 1e-6))
            z_down = task_press.press_height(
                pose_7[2], True, tip_7, compression, press.compression,
                task_press.PressConfig(search_step=step),
            )  # fmt: skip
            pose_7 = pose_7.at[2].set(jnp.where(down, z_down, z_up))
    quat_4 = pose_7[3:]
    if rules.max_turn_deg is not None:
        quat_4 = geometry.limit_turn(tip_7[3:], pose_7[3:], float(np.radians(rules.max_turn_deg)))
    trans_3 = pose_7[:3]
    if box is not None:
        lo_3, hi_3 = box
        trans_3 = jnp.clip(pose_7[:3], jnp.minimum(lo_3, tip_7[:3]), jnp.maximum(hi_3, tip_7[:3]))
    target_7 = jnp.concatenate([trans_3, quat_4])
    target_7 = jnp.where(jnp.all(jnp.isfinite(target_7)), target_7, tip_7)
    return RuledTarget(target_7, down, risen)
