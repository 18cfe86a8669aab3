"""The expert you can ask: its command from any state of the pen, not only from its own.

The scripted expert's `task.expert.Plan` is a pose series in time. `command` turns it into
feedback for one seed (pure JAX; the engine vmaps it), so the expert can label the states a
learner or a noisy execution visits (DART: `task.dart`; DAgger;
docs/decisions.md#feedback-expert):

- **reference.** Besides the plan's commands, the expert knows where its pen goes when it
  executes them without noise (`tip_Tx3`, the measured tip of a noise-free replay): the
  servo lags its commands, so a pen that is on the plan is at the reference tip, not at the
  commanded pose.
- **phase** (`next_phase`): the plan step the pen is at. Of the steps phase .. phase +
  `max_skip`, the one whose reference tip is nearest (where the plan presses, in x-y and in
  the height more than `press_tol` above it), where waiting costs `wait_cost` and each step
  beyond the next `skip_cost`: it advances one step while the pen is near its path (the
  plan's own timing), waits for a slow or stalled pen (for `max_wait` steps, then leads it
  on), catches up with one clearly ahead (more than `skip_after` from the next step's
  reference), never goes backwards, and does not skip through a pause (a press, a hold) where
  the reference tips lie together. A pen a few mm ahead (noise) is brought back rather than
  followed: followed, it is commanded on from where it is, and the drift becomes speed.
- **position**: from where the pen is, the plan's own step (its next command less its
  reference tip: the motion and servo lead the replay had there) plus `gain` times the pen's
  offset from the reference, that return at most `max_return` long: a pen far off its path
  is brought back at about the plan's writing speed, not sent in one jump. Where the plan
  presses, the return is in x-y and the height is by feel (`task.press.press_height`).
- **pen**: down where the plan is down, once the pen touches or is within `press_tol` of the
  reference (a press does not start off the path; until the pen is back it holds its height,
  and the phase waits at the press's start: `planner`). A pen that keeps touching where the
  phase says lifted, on a stroke ahead, brings the phase there (`resync`).
- **orientation** likewise: from the pen's orientation, the plan's own turn at that phase
  (its next command's orientation relative to the reference's, `quat_Tx4`) and a return
  towards the reference orientation of at most `turn_return_deg` a step, so a pen that fell
  behind in orientation (a stall) is not turned in one jump.

On the expert's own noise-free states the offsets are zero and the phase is the step, so the
command is the plan's.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp

from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.task import press as task_press


@dataclasses.dataclass(frozen=True)
class FeedbackConfig:
    """How the expert corrects a pen that is off its plan (m, steps).

    Attributes:
      wait_cost: the phase staying where it was costs this much distance, m.
      skip_cost: each step the phase moves beyond the next costs this much distance, m.
      max_skip: the phase moves at most this many steps in one control step.
      skip_after: the phase moves more than one step only for a pen more than this from the
        next step's reference, m (DART's drift is 2 mm; the plan writes up to 4.7 mm a step).
      gain: the command moves the pen back by this multiple of its offset from the
        reference (beyond the plan's own step; > 1 makes up for the servo's lag).
      max_return: that return is at most this long, m (the plan writes 2 mm a step,
        median, at most 4.7 mm).
      turn_return_deg: the orientation's return towards the reference is `gain` times its
        offset, at most this many degrees a step.
      press_tol: a press that is due starts only within this of the reference (x-y), and a
        pen more than this above a pressed reference tip is off it (`next_phase`), m.
      resync_steps, resync_after: a pen that has touched the paper for `resync_after` steps
        while the plan at the phase is lifted is on a stroke the phase has not reached: the
        phase moves to the first pressed step within `resync_steps` ahead whose reference
        is within `press_tol` of the pen (a policy that travels faster than the plan).
      max_wait: after the phase has waited this many steps in a row for a pen that does not
        come on, it moves on one step a control step (the plan's pace), leading the pen on;
        a press that is due still waits for the pen (`planner`).
    """

    wait_cost: float = 0.0005
    skip_cost: float = 0.002
    max_skip: int = 4
    skip_after: float = 0.005
    resync_steps: int = 40
    resync_after: int = 3
    max_wait: int = 10
    gain: float = 2.0
    max_return: float = 0.003
    turn_return_deg: float = 1.5
    press_tol: float = 0.002

    def __post_init__(self):
        for name in (
            "wait_cost", "skip_cost", "skip_after", "gain", "max_return", "turn_return_deg",
            "press_tol",
        ):  # fmt: skip
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0):
                raise ConfigError(f"FeedbackConfig.{name}={value!r}: must be a number > 0")
        for name in ("max_skip", "resync_steps", "resync_after", "max_wait"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"FeedbackConfig.{name}={value!r}: must be an int >= 1")


REVISION = 4
"""The revision of what the expert commands, recorded with its labels (`meta`): a recording
of another revision is stale. Bump it with any change to the expert's behaviour."""


def meta() -> str:
    """What a recording's "feedback" metadata holds: the revision and the `FeedbackConfig`."""
    return json.dumps({"revision": REVISION, **dataclasses.asdict(FeedbackConfig())})


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """One plan as the expert executes it (one seed; leading axes when batched).

    Attributes:
      pose_Tx7: the plan's command per step (tip xyz m + quaternion wxyz).
      down_T: bool, the plan presses at that step.
      tip_Tx3: the measured tip of the plan's noise-free replay at each control step, m (the
        engine's `pose_BxTx7[b, :, :3]`: row k is where the pen is when command k + 1 is sent).
      quat_Tx4: that replay's measured pen orientation (unit wxyz), aligned as `tip_Tx3`.
      press: the compression the expert presses with, m.
      last: int32, the plan's last step (rows after it repeat it).
    """

    pose_Tx7: jax.Array
    down_T: jax.Array
    tip_Tx3: jax.Array
    quat_Tx4: jax.Array
    press: jax.Array
    last: jax.Array


def next_phase(ref: Reference, phase, tip_3, cfg: FeedbackConfig = FeedbackConfig()):
    """The plan step the pen at `tip_3` is at, given the phase of the step before (int32):
    of steps phase .. phase + max_skip the nearest reference tip (where the plan presses, in
    x-y and the height more than `press_tol` above it), waiting costing `wait_cost` and each
    step beyond the next `skip_cost`."""
    offsets = jnp.arange(cfg.max_skip + 1)
    ahead = jnp.clip(phase + offsets, 0, ref.last)
    diff = ref.tip_Tx3[ahead] - tip_3
    # Pressed, the height is by feel: only a pen more than press_tol above the reference is off
    # (measured in x-y alone, a lifted pen off in x-y stayed at a stroke's last pressed step,
    # while the lift's lead raised it step after step: docs/decisions.md#feedback-expert).
    above = jnp.maximum(-diff[:, 2] - cfg.press_tol, 0.0)
    diff = diff.at[:, 2].set(jnp.where(ref.down_T[ahead], above, diff[:, 2]))
    dist = jnp.linalg.norm(diff, axis=-1)
    cost = jnp.where(offsets == 0, cfg.wait_cost, cfg.skip_cost * jnp.maximum(offsets - 1, 0))
    # Only a pen clearly ahead is followed: one a drift ahead is brought back (#feedback-expert).
    cost = jnp.where((offsets >= 2) & (dist[1] <= cfg.skip_after), jnp.inf, cost)
    return ahead[jnp.argmin(dist + cost)].astype(jnp.int32)


def command(
    ref: Reference, phase, pose_7, compression, wait=False,
    cfg: FeedbackConfig = FeedbackConfig(),
    press_cfg: task_press.PressConfig = task_press.PressConfig(),
):  # fmt: skip
    """The expert's command for a pen at plan step `phase`: (target_7, pen_down bool).

    Args:
      ref: the plan and its reference tips.
      phase: the pen's plan step (`next_phase`), int32.
      pose_7: the measured pen pose (tip xyz m + quaternion wxyz).
      compression: the measured compression, m.
      wait: bool, the phase is waiting for the pen (`planner`): the command only brings it
        back to the reference tip, without the plan's step on, and the pen stays up.
    """
    k = jnp.minimum(phase + 1, ref.last)
    pressing = ref.down_T[k]  # the plan presses: its height is by feel, the return in x-y
    offset_3 = ref.tip_Tx3[phase] - pose_7[:3]
    offset_3 = offset_3.at[2].multiply(jnp.where(pressing, 0.0, 1.0))
    back = cfg.gain * offset_3
    back = back * jnp.minimum(1.0, cfg.max_return / jnp.maximum(jnp.linalg.norm(back), 1e-12))
    # pen + (plan's next - reference tip) + back, written so that no offset gives the plan's
    # command bit for bit.
    base_3 = jnp.where(wait, ref.tip_Tx3[phase], ref.pose_Tx7[k, :3])
    target_3 = base_3 + back - offset_3
    touching = compression > press_cfg.touch
    near = jnp.linalg.norm(offset_3[:2]) <= cfg.press_tol
    down = pressing & (touching | near) & ~jnp.asarray(wait)
    z_plan = jnp.where(pressing & ~down, jnp.maximum(target_3[2], pose_7[2]), target_3[2])
    z = task_press.press_height(z_plan, down, pose_7, compression, ref.press, press_cfg)
    quat_4 = _orientation(ref, phase, k, pose_7[3:], wait, cfg)
    return ref.pose_Tx7[k].at[:2].set(target_3[:2]).at[2].set(z).at[3:].set(quat_4), down


def _orientation(ref: Reference, phase, k, quat_4, wait, cfg: FeedbackConfig):
    """The command's orientation (unit wxyz): the pen's, turned by the plan's own turn at
    `phase` (none while waiting) and `gain` times its offset from the reference orientation,
    that return at most `turn_return_deg`; the plan's own where the pen is on its reference."""
    q_ref = ref.quat_Tx4[phase]
    # The pen's rotation onto its reference, as a rotation vector.
    back_3 = cfg.gain * geometry.so3_log(geometry.quat_mul(q_ref, geometry.quat_conj(quat_4)))
    limit = math.radians(cfg.turn_return_deg)
    back_3 = back_3 * jnp.minimum(1.0, limit / jnp.maximum(jnp.linalg.norm(back_3), 1e-12))
    lead = geometry.quat_mul(ref.pose_Tx7[k, 3:], geometry.quat_conj(q_ref))  # the plan's own turn
    lead = jnp.where(jnp.asarray(wait), jnp.asarray([1.0, 0.0, 0.0, 0.0], lead.dtype), lead)
    q = geometry.quat_mul(lead, geometry.quat_mul(geometry.axis_angle_quat(back_3), quat_4))
    q = q / jnp.linalg.norm(q)
    q = jnp.where(q[0] < 0, -q, q)
    # On the reference (no offset) the plan's command bit for bit, as for the position.
    return jnp.where(jnp.all(quat_4 == q_ref) & ~jnp.asarray(wait), ref.pose_Tx7[k, 3:], q)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Label:
    """The expert's answer at one step (what the engine records as `Rollout.trace`).

    Attributes:
      pose_7: its command, tip xyz m + quaternion wxyz.
      down: bool, it presses.
      phase: int32, the plan step it found the pen at.
    """

    pose_7: jax.Array
    down: jax.Array
    phase: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """`planner`'s state for one seed (`initial_state` batches it).

    Attributes:
      ref: the plan and its reference tips.
      phase: the plan step the pen was at last step (-1 before the first).
      trace: the last step's `Label` (recorded by the engine).
      lost: int32, steps the pen has touched while the plan at the phase was lifted.
      waited: int32, steps in a row the phase has not moved on by itself.
    """

    ref: Reference
    phase: jax.Array
    trace: Label
    lost: jax.Array
    waited: jax.Array


def initial_state(refs: Reference, start_7) -> PlannerState:
    """The batched `planner` state: references (leading axis B) and the start poses (B, 7)
    (the plans' first rows)."""
    B = refs.last.shape[0]
    full = lambda v: jnp.full((B,), v, jnp.int32)  # noqa: E731
    start_7 = jnp.asarray(start_7, jnp.float32)
    return PlannerState(
        ref=refs,
        phase=full(-1),
        trace=Label(start_7, jnp.zeros(B, bool), full(0)),
        lost=full(0),
        waited=full(0),
    )


def resync(
    ref: Reference, phase, lost, tip_xy, compression, cfg: FeedbackConfig = FeedbackConfig(),
    press_cfg: task_press.PressConfig = task_press.PressConfig(),
):  # fmt: skip
    """(phase, lost): a pen that has touched for `resync_after` steps while the plan at
    `phase` is lifted moves the phase to the first pressed step ahead (within `resync_steps`)
    whose reference tip is within `press_tol` of it; `lost` counts those steps."""
    k = jnp.minimum(phase + 1, ref.last)
    off_plan = (compression > press_cfg.touch) & ~ref.down_T[k]
    lost = jnp.where(off_plan, lost + 1, 0)
    ahead = jnp.clip(phase + 1 + jnp.arange(cfg.resync_steps), 0, ref.last)
    near = jnp.linalg.norm(ref.tip_Tx3[ahead, :2] - tip_xy, axis=-1) <= cfg.press_tol
    found = ref.down_T[ahead] & near
    jump = (lost >= cfg.resync_after) & jnp.any(found)
    phase = jnp.where(jump, ahead[jnp.argmax(found)], phase).astype(jnp.int32)
    return phase, jnp.where(jump, 0, lost)


def planner(state: PlannerState, obs, window=None, cfg: FeedbackConfig = FeedbackConfig()):
    """The engine planner (`world.engine`): the expert's label of the measured state, executed
    as it is (DART executes it with noise: `task.dart.planner`); the label is the trace.

    window: None, or (lo, hi) int32: the phase stays within plan steps lo .. hi (DAgger: the
    steps of the stroke the learner's guide shows; a phase before lo starts at lo).
    cfg: the expert's settings, for every part of the label.
    """
    ref = state.ref
    prev = state.phase
    if window is not None:
        lo, hi = window
        prev = jnp.where(prev < lo, lo - 1, jnp.minimum(prev, hi))
    phase = next_phase(ref, prev, obs.pose_7[:3], cfg)
    # A pen that does not come on (a stalled learner) is led on at the plan's pace.
    waited = jnp.where(phase > prev, 0, state.waited + 1)
    phase = jnp.where(waited > cfg.max_wait, jnp.minimum(prev + 1, ref.last), phase)
    phase, lost = resync(ref, phase, state.lost, obs.pose_7[:2], obs.compression, cfg)
    held = jnp.maximum(prev, 0)
    if window is not None:
        phase, held = jnp.clip(phase, lo, hi), jnp.clip(held, lo, hi)
    target, down = command(ref, phase, obs.pose_7, obs.compression, cfg=cfg)
    # A press that is due waits for the pen: the phase does not move on into it while the pen
    # is still on its way back (a stroke is not skipped because its start came too soon).
    wait = ref.down_T[jnp.minimum(phase + 1, ref.last)] & ~down
    phase = jnp.where(wait, held, phase)
    target, down = jax.tree.map(
        lambda a, b: jnp.where(wait, a, b),
        command(ref, phase, obs.pose_7, obs.compression, wait=True, cfg=cfg),
        (target, down),
    )
    new = dataclasses.replace(
        state, phase=phase, trace=Label(target, down, phase), lost=lost, waited=waited
    )
    return target, new
