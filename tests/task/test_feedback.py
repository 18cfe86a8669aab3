"""The expert you can ask (`task.feedback`) in a kinematic world: its own states, a displaced
pen, a stalled one (DART's noise: tests/task/test_dart.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from kinematic_pen import LAG, Obs, compression, kinematic_rollout, move, return_xy, straight_plan

from calligrax.errors import ConfigError
from calligrax.task import feedback


def _state(ref):
    refs = jax.tree.map(lambda x: jnp.asarray(x)[None], ref)
    return jax.tree.map(lambda x: x[0], feedback.initial_state(refs, ref.pose_Tx7[:1]))


def _rollout(ref, start_tip_3, kick_step, kick_xy, state, extra=0):
    """`kinematic_rollout` of the expert's own execution (`feedback.planner`)."""
    return kinematic_rollout(feedback.planner, ref, start_tip_3, kick_step, kick_xy, state, extra)


def test_on_its_own_states_the_expert_commands_itsstraight_plan():
    ref = straight_plan()
    tips, labels, sent = _rollout(ref, ref.tip_Tx3[0], -1, jnp.zeros(2), _state(ref))
    np.testing.assert_array_equal(np.asarray(labels.phase), np.arange(79))
    # (x-y: the kinematic pen feels no touch, so a press searches down to the paper.)
    np.testing.assert_allclose(np.asarray(tips)[:, :2], ref.tip_Tx3[:79, :2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(labels.pose_7[:, :2]), ref.pose_Tx7[1:, :2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(labels.pose_7[:, 3:]), ref.pose_Tx7[1:, 3:], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(labels.down), np.asarray(ref.down_T[1:]))
    # Lifted, the height is the plan's; the label is what is executed.
    up = ~np.asarray(ref.down_T[1:])
    np.testing.assert_allclose(np.asarray(labels.pose_7[up, 2]), ref.pose_Tx7[1:][up, 2], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(sent), np.asarray(labels.pose_7))


@pytest.mark.parametrize("kick_mm", [(0.0, 10.0), (0.0, -10.0), (-7.0, 7.0)])
def test_a_displaced_pen_returns_to_the_path_within_eight_steps(kick_mm):
    ref = straight_plan()
    kick = jnp.asarray(kick_mm, jnp.float32) * 1e-3
    tips, labels, _ = _rollout(ref, ref.tip_Tx3[0], 40, kick, _state(ref), extra=10)
    tips, phase = np.asarray(tips), np.asarray(labels.phase)
    off = np.linalg.norm(tips[:, :2] - np.asarray(ref.tip_Tx3)[phase, :2], axis=1)
    assert off[40] > 0.006
    back = 40 + int(np.flatnonzero(off[40:] < 0.0005)[0])
    assert back - 40 <= 8, f"back on the path after {back - 40} steps"
    # The phase waits for it (the kinematic pen feels no touch: pushed, it is no longer near, the
    # press waits until it is back), then goes on along the stroke, never backwards, and
    # finishes the plan.
    assert phase[back] <= 41
    assert np.all(np.diff(phase) >= 0) and phase[-1] >= 75
    # The return is bounded: from the pen, the label is the plan's own step plus at most
    # max_return, so a pen 10 mm off is brought back over several steps, not in one jump.
    cfg = feedback.FeedbackConfig()
    back = return_xy(ref, tips, labels)
    assert np.linalg.norm(back, axis=1).max() <= cfg.max_return + 1e-6
    assert np.linalg.norm(back[40]) > cfg.max_return - 1e-6  # capped at the push


def test_a_pen_pushed_ahead_along_its_stroke_moves_the_phase_ahead():
    ref = straight_plan()
    _, labels, _ = _rollout(
        ref, ref.tip_Tx3[0], 40, jnp.asarray([0.009, 0.0], jnp.float32), _state(ref)
    )
    phase = np.asarray(labels.phase)
    assert phase[40] - phase[39] >= 3  # 9 mm ahead: three of the plan's 3 mm steps
    assert np.all(np.diff(phase) >= 0)


def test_bad_settings_are_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"FeedbackConfig.max_skip=0"):
        feedback.FeedbackConfig(max_skip=0)


def test_a_pen_writing_a_stroke_the_phase_has_not_reached_brings_the_phase_there():
    """A policy that travels faster than the plan presses on the stroke while the phase is
    still in the air: after `resync_after` touching steps the phase jumps to that stroke."""
    ref = straight_plan()  # pressed from step 30, 3 mm a step
    cfg = feedback.FeedbackConfig()
    pen = ref.tip_Tx3[34, :2]
    touch = jnp.float32(0.0015)
    phase, lost = feedback.resync(ref, jnp.int32(20), jnp.int32(0), pen, touch)
    assert (int(phase), int(lost)) == (20, 1)  # one touching step is a lag, not a new stroke
    phase, lost = feedback.resync(ref, jnp.int32(20), jnp.int32(cfg.resync_after - 1), pen, touch)
    assert (int(phase), int(lost)) == (34, 0)
    # Not touching, or touching far from any stroke ahead: the phase stays.
    phase, lost = feedback.resync(ref, jnp.int32(20), jnp.int32(5), pen, jnp.float32(0.0))
    assert (int(phase), int(lost)) == (20, 0)
    far = pen + jnp.asarray([0.0, 0.01])
    phase, _ = feedback.resync(ref, jnp.int32(20), jnp.int32(5), far, touch)
    assert int(phase) == 20
    # Where the plan presses, touching is on the plan: nothing to count.
    phase, lost = feedback.resync(ref, jnp.int32(34), jnp.int32(5), pen, touch)
    assert (int(phase), int(lost)) == (34, 0)


def test_a_window_keeps_the_phase_within_its_steps():
    """`planner(window=(lo, hi))`: a phase behind lo starts at lo, one that would pass hi stays
    at hi, and inside the window it is the unwindowed phase."""
    ref = straight_plan()
    state = _state(ref)

    def phase(prev, tip_step, window):
        st = dataclasses.replace(state, phase=jnp.int32(prev))
        obs = Obs(jnp.concatenate([ref.tip_Tx3[tip_step], ref.pose_Tx7[0, 3:]]), 0.0, 1)
        return int(feedback.planner(st, obs, window=window)[1].phase)

    assert phase(50, 51, None) == 51
    assert phase(50, 51, (40, 60)) == 51  # inside: unchanged
    assert phase(10, 10, (40, 60)) >= 40  # behind: moved on to the window
    assert phase(71, 75, None) > 71  # (lifted: no press to wait for)
    assert phase(71, 75, (40, 71)) == 71  # ahead: held at its end


def test_a_pen_lifted_off_its_stroke_goes_on_and_does_not_climb():
    """A pen that lifts at its stroke's end 3 mm behind in x and 4 mm up: the phase leaves the
    last pressed step (the pen is above it), and the pen rises to the plan's height, not
    beyond (in x-y alone the last pressed step stayed nearest, and the lift's lead raised the
    pen step after step)."""
    ref = straight_plan()  # the last press is step 69, then 10 mm up
    pen = ref.tip_Tx3[69] + jnp.asarray([-0.003, 0.0, 0.004])
    state = dataclasses.replace(_state(ref), phase=jnp.int32(69))
    step = jax.jit(lambda st, p, k: feedback.planner(st, Obs(p, compression(p[:3]), k)))
    heights = []
    for k in range(70, 110):
        sent, state = step(state, jnp.concatenate([pen, ref.pose_Tx7[0, 3:]]), k)
        pen = move(pen, sent[:3])
        heights.append(float(pen[2]))
    assert int(state.phase) == 79
    assert max(heights) <= float(ref.pose_Tx7[-1, 2]) + 0.002
    # Pressed, the height counts only above press_tol: on the paper, x-y alone decides.
    pen = ref.tip_Tx3[50].at[2].add(0.001)
    assert int(feedback.next_phase(ref, jnp.int32(49), pen)) == 50


def test_a_pen_that_does_not_come_on_is_led_on_at_the_plans_pace():
    """A pen frozen mid-stroke: the phase waits `max_wait` steps, then moves on one step a
    control step, and the label asks the pen on along the stroke (its return capped)."""
    ref = straight_plan()
    cfg = feedback.FeedbackConfig()
    pen = jnp.concatenate([ref.tip_Tx3[50], ref.pose_Tx7[0, 3:]])
    state = dataclasses.replace(_state(ref), phase=jnp.int32(50))
    step = jax.jit(lambda st, k: feedback.planner(st, Obs(pen, compression(pen[:3]), k)))
    phases, xs = [], []
    for k in range(cfg.max_wait + 10):
        _, state = step(state, k)
        phases.append(int(state.phase))
        xs.append(float(state.trace.pose_7[0]))
    assert phases[: cfg.max_wait] == [50] * cfg.max_wait
    assert phases[cfg.max_wait :] == list(range(51, 61))
    # The label asks the pen on along the stroke: the plan's step plus the capped return.
    lead = float(ref.pose_Tx7[61, 0] - ref.tip_Tx3[60, 0])
    np.testing.assert_allclose(xs[-1] - float(pen[0]), lead + cfg.max_return, atol=1e-6)


def test_a_pen_a_drift_ahead_is_brought_back_not_followed():
    """Pushed 3 mm ahead along its stroke (under `skip_after`), the pen is not followed: the
    phase goes on one step at a time and the pen comes back onto the reference. Followed, the
    label is the plan's step from where the pen is, and a drift ahead becomes speed."""
    ref = straight_plan()  # 3 mm a step while pressed
    cfg = feedback.FeedbackConfig()
    kick = jnp.asarray([0.003, 0.0], jnp.float32)
    tips, labels, _ = _rollout(ref, ref.tip_Tx3[0], 50, kick, _state(ref))
    tips, phase = np.asarray(tips), np.asarray(labels.phase)
    assert cfg.skip_after > 0.003
    assert np.all(np.diff(phase[45:65]) == 1)  # (pressed from step 42 on)
    off = np.linalg.norm(tips[:, :2] - np.asarray(ref.tip_Tx3)[phase, :2], axis=1)
    assert off[50] > 0.0025 and off[55] < 0.0005
    # With the skip allowed at any distance, the same push moves the phase two steps at once.
    eager = dataclasses.replace(cfg, skip_after=1e-6)
    pen = ref.tip_Tx3[50].at[0].add(0.003)
    assert int(feedback.next_phase(ref, jnp.int32(49), pen, eager)) == 51
    assert int(feedback.next_phase(ref, jnp.int32(49), pen, cfg)) == 50


def _turning_plan(deg_per_step: float = 2.0):
    """`straight_plan()` whose pen turns about z by `deg_per_step` a step while it presses; the
    reference orientations are the lagged pen's."""
    ref = straight_plan()
    T = ref.pose_Tx7.shape[0]
    down = np.asarray(ref.down_T)
    angle = np.radians(deg_per_step) * np.cumsum(down)
    quat = np.stack([np.cos(angle / 2), 0 * angle, 0 * angle, np.sin(angle / 2)], 1)
    rq = np.zeros((T, 4), np.float32)
    rq[0] = quat[0]
    for k in range(1, T):
        rq[k] = _turn(rq[k - 1], quat[k])
    pose = np.asarray(ref.pose_Tx7).copy()
    pose[:, 3:] = quat
    return dataclasses.replace(ref, pose_Tx7=jnp.asarray(pose), quat_Tx4=jnp.asarray(rq))


def _turn(q_4, command_4):
    """The lagged pen's orientation one step on towards its command (normalized lerp)."""
    q = np.asarray(q_4) + LAG * (np.asarray(command_4) - np.asarray(q_4))
    return (q / np.linalg.norm(q)).astype(np.float32)


def _angle_deg(q_4, r_4):
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q_4, r_4)))))))


def test_the_label_turns_the_pen_back_at_a_bounded_rate():
    """A turning stroke: on its own states the label's orientation is the plan's; a pen whose
    orientation stood still for 6 steps (a stall) is turned back by the plan's own turn plus at
    most `turn_return_deg` a step, not by the whole offset at once."""
    ref = _turning_plan()
    cfg = feedback.FeedbackConfig()
    state = _state(ref)
    step = jax.jit(lambda st, p, k: feedback.planner(st, Obs(p, compression(p[:3]), k)))
    pen = jnp.concatenate([ref.tip_Tx3[0], ref.quat_Tx4[0]])
    for k in range(45):  # its own states: the label is the plan's next command
        sent, state = step(state, pen, k)
        np.testing.assert_allclose(
            np.asarray(sent[3:]), np.asarray(ref.pose_Tx7[k + 1, 3:]), atol=1e-6
        )
        pen = jnp.concatenate([move(pen[:3], sent[:3]), jnp.asarray(_turn(pen[3:], sent[3:]))])
    # The orientation stands still for 6 steps while the pen goes on along its path.
    frozen = pen[3:]
    for k in range(45, 51):
        sent, state = step(state, pen, k)
        pen = jnp.concatenate([move(pen[:3], sent[:3]), frozen])
    phase = int(state.phase)
    behind = _angle_deg(np.asarray(frozen), np.asarray(ref.quat_Tx4[phase]))
    assert behind > 8.0  # the plan turned on, 2 degrees a step
    sent, state = step(state, pen, 51)
    k = int(state.phase) + 1
    lead = _angle_deg(np.asarray(ref.pose_Tx7[k, 3:]), np.asarray(ref.quat_Tx4[k - 1]))
    turn = _angle_deg(np.asarray(sent[3:]), np.asarray(frozen))
    assert turn <= lead + cfg.turn_return_deg + 1e-3
    assert turn >= lead + cfg.turn_return_deg - 0.5  # it does turn back (capped), not only on
    assert _angle_deg(np.asarray(ref.pose_Tx7[k, 3:]), np.asarray(frozen)) > turn + 5.0
