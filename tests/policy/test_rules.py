"""The planner's hand rules as data: one pure function, a preset that switches them off, and
overrides through the one config parser (`calligrax.config`)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PLAIN_RULES

from calligrax.errors import ConfigError
from calligrax.policy import rules
from calligrax.policy.rules import PlannerRules
from calligrax.train.config import TrainConfig, apply_overrides

PRESS_Z = 0.002
PRESS = rules.PressHeights(z=PRESS_Z, compression=0.0015)
TIP = jnp.asarray([0.42, 0.0, 0.010, 1.0, 0.0, 0.0, 0.0], jnp.float32)
AIR = jnp.float32(0.0)  # the pen's compression in the air
APPLY = jax.jit(rules.apply_rules, static_argnames=("rules", "press"))


def _turned(deg: float) -> np.ndarray:
    half = np.radians(deg) / 2
    return np.array([np.cos(half), np.sin(half), 0.0, 0.0], np.float32)


def test_without_rules_the_prediction_is_the_target():
    pred = jnp.asarray([0.9, -0.5, -0.2, *_turned(40.0)], jnp.float32)  # far, deep, turned
    for logit in (5.0, -5.0):
        out = APPLY(PlannerRules.none(), pred, jnp.float32(logit), TIP, jnp.bool_(False),
                    jnp.bool_(False), PRESS, None, AIR)  # fmt: skip
        np.testing.assert_array_equal(out.target_7, pred)
        assert bool(out.pen_down) == (logit > 0)
    # Only a non-finite prediction is still replaced by the measured pose.
    bad = pred.at[0].set(jnp.nan)
    out = APPLY(PlannerRules.none(), bad, jnp.float32(1.0), TIP, jnp.bool_(False),
                jnp.bool_(True), PRESS, None, AIR)  # fmt: skip
    np.testing.assert_array_equal(out.target_7, TIP)


def test_plain_rules_by_hand():
    r = PLAIN_RULES
    box = tuple(jnp.asarray(v) for v in rules.safety_bounds(r, (0.42, 0.0, 0.0005), 0.075))
    pred = jnp.asarray([0.9, 0.0, 0.0095, *_turned(40.0)], jnp.float32)
    down = APPLY(r, pred, jnp.float32(5.0), TIP, jnp.bool_(False), jnp.bool_(True), PRESS, box, AIR)
    # Pressed: 1.5 mm down from the tip, not to the predicted height; x clipped to the box;
    # turned by the 3.3 deg limit towards the 40 deg prediction.
    np.testing.assert_allclose(down.target_7[:3], [0.515, 0.0, 0.010 - 0.0015], atol=1e-6)
    t = 3.3 / 40.0  # normalized linear interpolation, by hand
    q = (1 - t) * np.array([1.0, 0, 0, 0]) + t * _turned(40.0)
    np.testing.assert_allclose(down.target_7[3:], q / np.linalg.norm(q), atol=1e-6)
    assert bool(down.pen_down) and bool(down.risen)
    # A predicted rise of more than 0.3 mm is a lift: after a press, held up at 6 + 1 mm.
    rise = pred.at[2].set(0.0104)
    up = APPLY(r, rise, jnp.float32(5.0), TIP, jnp.bool_(True), jnp.bool_(True), PRESS, box, AIR)
    assert not bool(up.pen_down) and not bool(up.risen)
    np.testing.assert_allclose(up.target_7[2], max(0.0104, PRESS_Z + 0.007), atol=1e-6)


def _rules(*overrides: str) -> PlannerRules:
    """The rules of `TrainConfig()` with `rules.*` overrides, through the one parser."""
    return apply_overrides(TrainConfig(), *overrides).rules


def test_rules_are_set_as_any_config_field_with_two_presets():
    r = _rules("rules.max_turn_deg=5", "rules.press=false", "rules.press_step=none")
    assert r == dataclasses.replace(PlannerRules(), max_turn_deg=5.0, press=False, press_step=None)
    assert _rules("rules=none") == PlannerRules.none()
    assert _rules("rules=none", "rules=default") == PlannerRules()
    # A preset, then fields on top of it, in order.
    on = _rules("rules=none", "rules.safety_box=on")
    assert on == dataclasses.replace(PlannerRules.none(), safety_box=True)
    with pytest.raises(
        ConfigError, match=r"'rules\.turn'; valid fields of rules: press, press_step"
    ):
        _rules("rules.turn=3")
    with pytest.raises(ConfigError, match=r"rules\.press='maybe': expected true or false$"):
        _rules("rules.press=maybe")
    with pytest.raises(ConfigError, match=r"rules\.rise_margin='none': expected a number$"):
        _rules("rules.rise_margin=none")
    with pytest.raises(
        ConfigError,
        match=r"rules='all': rules is a section; give one of its presets \(default, none\)",
    ):
        _rules("rules=all")
    with pytest.raises(ConfigError, match=r"max_turn_deg=-1.0: must be a finite number >= 0"):
        PlannerRules(max_turn_deg=-1.0)
    assert PlannerRules.none().to_dict()["max_turn_deg"] is None


def test_a_rule_switched_off_by_the_parser_is_off_in_the_jitted_rule():
    pred = jnp.asarray([0.42, 0.0, 0.010, *_turned(40.0)], jnp.float32)
    args = (pred, jnp.float32(-5.0), TIP, jnp.bool_(False), jnp.bool_(True), None, None, AIR)
    limited = APPLY(_rules(), *args)
    free = APPLY(_rules("rules.max_turn_deg=none"), *args)
    np.testing.assert_array_equal(free.target_7, pred)  # turned as predicted
    t = 3.3 / 40.0  # the default's limit, 3.3 deg a step: normalized linear interpolation
    q = (1 - t) * np.array([1.0, 0, 0, 0]) + t * _turned(40.0)
    np.testing.assert_allclose(limited.target_7[3:], q / np.linalg.norm(q), atol=1e-6)


def test_press_by_feel_holds_the_compression_on_any_sheet():
    # Touching with 0.5 mm too little or too much compression, on a sheet of unknown height:
    # the target goes to the felt surface minus the demonstrations' 1.5 mm, whatever the
    # prediction asks (no lift at the stroke's end: no count of steps there).
    r = PlannerRules(lift_at_end=None, lead_on=None, approach=None)
    pred = jnp.asarray([0.42, 0.0, -0.01, 1.0, 0.0, 0.0, 0.0], jnp.float32)  # far down
    for sheet_z in (-0.0015, 0.0, 0.0015):
        for c in (0.001, 0.002):
            tip = TIP.at[2].set(sheet_z - c)  # the holder's tip is c under the felt surface
            out = APPLY(r, pred, jnp.float32(5.0), tip, jnp.bool_(True), jnp.bool_(True),
                        PRESS, None, jnp.float32(c))  # fmt: skip
            assert bool(out.pen_down)
            np.testing.assert_allclose(out.target_7[2], sheet_z - 0.0015, atol=1e-7)
    # Not touching yet: down by press_step from the measured tip, past any planned height.
    out = APPLY(r, pred, jnp.float32(5.0), TIP, jnp.bool_(False), jnp.bool_(True), PRESS,
                None, AIR)  # fmt: skip
    np.testing.assert_allclose(out.target_7[2], 0.010 - r.press_step, atol=1e-7)
    with pytest.raises(ConfigError, match="presses by feel: pass the measured compression"):
        rules.apply_rules(r, pred, jnp.float32(5.0), TIP, jnp.bool_(False), jnp.bool_(True),
                          PRESS, None)  # fmt: skip


def test_a_pen_pressed_at_its_stroke_end_lifts_after_lift_at_end_steps():
    r = PlannerRules(lead_on=None, approach=None)  # the default's lift_at_end=20
    assert r.lift_at_end == 20
    tip = TIP.at[2].set(PRESS_Z - 0.0015)  # pressed, the demonstrations' compression
    pred = tip.at[2].set(PRESS_Z - 0.004)  # the decoder presses on
    c = jnp.float32(0.0015)
    for steps, lifted in ((0, False), (19, False), (20, True), (150, True)):
        out = APPLY(r, pred, jnp.float32(5.0), tip, jnp.bool_(True), jnp.bool_(True), PRESS,
                    None, c, jnp.int32(steps))  # fmt: skip
        assert bool(out.pen_down) == (not lifted)
        if lifted:  # up, and at least END_LIFT above the press height
            np.testing.assert_allclose(out.target_7[2], PRESS_Z + rules.END_LIFT, atol=1e-7)
        else:
            np.testing.assert_allclose(out.target_7[2], PRESS_Z - 0.0015, atol=1e-6)
    # Off, any count presses on; on, the count must be passed.
    off = PlannerRules(lift_at_end=None, lead_on=None, approach=None)
    out = APPLY(off, pred, jnp.float32(5.0), tip, jnp.bool_(True), jnp.bool_(True), PRESS, None,
                c, jnp.int32(150))  # fmt: skip
    assert bool(out.pen_down)
    with pytest.raises(ConfigError, match="pass end_steps"):
        rules.apply_rules(r, pred, jnp.float32(5.0), tip, jnp.bool_(True), jnp.bool_(True),
                          PRESS, None, c)  # fmt: skip


def test_the_end_count_counts_pressed_steps_at_the_stroke_end_only():
    count = jax.jit(rules.count_end_steps)
    length = jnp.float32(40.0)
    steps = jnp.int32(0)
    # pressed along the stroke, then at its end (within END_MARGIN = 1 unit), then lifted
    for pen_down, progress, want in ((True, 10.0, 0), (True, 38.5, 0), (True, 39.2, 1),
                                     (True, 40.0, 2), (True, 40.0, 3), (False, 40.0, 0),
                                     (True, 40.0, 1), (True, 0.0, 0)):  # fmt: skip
        steps = count(steps, jnp.bool_(pen_down), jnp.float32(progress), length)
        assert int(steps) == want


def test_a_lift_at_the_stroke_end_is_held_until_the_next_strokes_turn():
    count = jax.jit(rules.count_end_steps, static_argnums=4)
    length = jnp.float32(40.0)
    steps = jnp.int32(0)
    # Pressed at the end to the rule's N = 3, then up at the end: the count (and so the lift)
    # goes on, pressed or not, until the clock's next stroke (progress 0) resets it.
    for pen_down, progress, want in ((True, 40.0, 1), (True, 40.0, 2), (False, 40.0, 0),
                                     (True, 40.0, 1), (True, 40.0, 2), (True, 40.0, 3),
                                     (False, 40.0, 4), (False, 40.0, 5), (True, 40.0, 6),
                                     (False, 0.0, 0), (True, 0.0, 0)):  # fmt: skip
        steps = count(steps, jnp.bool_(pen_down), jnp.float32(progress), length, 3)
        assert int(steps) == want


def test_a_pressed_pen_stalled_lead_on_steps_is_led_to_its_stroke():
    r = PlannerRules(lift_at_end=None, approach=None)  # the default's lead_on=10
    assert r.lead_on == 10
    tip = TIP.at[2].set(PRESS_Z - 0.0015)  # pressed
    pred = tip.at[:2].add(0.0001)  # the decoder stays where it is
    lead = jnp.asarray([0.425, -0.003], jnp.float32)
    c = jnp.float32(0.0015)

    def target(steps, was_down=True, logit=5.0, rule=r):
        return APPLY(rule, pred, jnp.float32(logit), tip, jnp.bool_(was_down), jnp.bool_(True),
                     PRESS, None, c, None, jnp.int32(steps), lead)  # fmt: skip

    for steps, led in ((0, False), (9, False), (10, True), (200, True)):
        out = target(steps)
        np.testing.assert_allclose(out.target_7[:2], lead if led else pred[:2], atol=1e-7)
        assert bool(out.pen_down)  # the press goes on: only x and y are led
        np.testing.assert_allclose(out.target_7[2], PRESS_Z - 0.0015, atol=1e-6)
    # Not led: a pen that was up, or that the pen head lifts, or with the rule off.
    for out in (target(50, was_down=False), target(50, logit=-5.0),
                target(50, rule=PlannerRules(lift_at_end=None, lead_on=None, approach=None))):  # fmt: skip
        np.testing.assert_allclose(out.target_7[:2], pred[:2], atol=1e-7)
    with pytest.raises(ConfigError, match="pass still_steps"):
        rules.apply_rules(r, pred, jnp.float32(5.0), tip, jnp.bool_(True), jnp.bool_(True),
                          PRESS, None, c)  # fmt: skip


def test_the_still_count_counts_pressed_steps_whose_progress_stays_short_of_the_end():
    count = jax.jit(rules.count_still_steps)
    length = jnp.float32(40.0)
    steps, last = jnp.int32(0), jnp.float32(-1.0)  # -1: the stroke's turn began this step
    # pressed and still, then moving, then still at the end (within END_MARGIN), then lifted
    for pen_down, progress, want in ((True, 0.0, 0), (True, 0.0, 1), (True, 0.0, 2),
                                     (True, 2.5, 0), (True, 2.5, 1), (True, 39.5, 0),
                                     (True, 39.5, 0), (False, 10.0, 0), (False, 10.0, 0),
                                     (True, 10.0, 1)):  # fmt: skip
        steps = count(steps, jnp.bool_(pen_down), jnp.float32(progress), last, length)
        last = jnp.float32(progress)
        assert int(steps) == want


def test_a_pen_up_approach_steps_is_led_to_its_due_strokes_start():
    r = PlannerRules(lift_at_end=None, lead_on=None, approach=30, approach_glide=False)
    tip = TIP.at[2].set(0.021)  # hovering 21 mm up
    pred = tip.at[:2].add(0.0001)  # the decoder stays where it is, and presses
    start = jnp.asarray([0.430, -0.004], jnp.float32)  # 10.8 mm away in x and y

    def target(approaching, logit=5.0, at=tip, rule=r):
        return APPLY(rule, pred, jnp.float32(logit), at, jnp.bool_(False), jnp.bool_(True),
                     PRESS, None, AIR, None, None, None, jnp.bool_(approaching), start)  # fmt: skip

    out = target(True)
    step = out.target_7[:2] - tip[:2]
    np.testing.assert_allclose(np.linalg.norm(step), rules.APPROACH_STEP, rtol=1e-4)
    to = np.asarray(start - tip[:2])
    np.testing.assert_allclose(step / np.linalg.norm(step), to / np.linalg.norm(to), atol=1e-3)
    np.testing.assert_allclose(out.target_7[2], 0.021 - rules.APPROACH_STEP, atol=1e-7)
    assert not bool(out.pen_down)  # no press on the way, whatever the pen head says
    low = tip.at[2].set(PRESS_Z + 0.003)
    out = target(True, at=low)  # low already: the height goes to the hover
    np.testing.assert_allclose(out.target_7[2], PRESS_Z + rules.APPROACH_HOVER, atol=1e-7)
    # The glide: low and far off, the cap is the hover plus what is still to go after the step.
    glide = dataclasses.replace(r, approach_glide=True)
    out = target(True, at=low, rule=glide)
    left = np.linalg.norm(to) - rules.APPROACH_STEP
    np.testing.assert_allclose(out.target_7[2], PRESS_Z + rules.APPROACH_HOVER + left, atol=1e-6)
    assert float(out.target_7[2]) > float(low[2])
    near = low.at[:2].set(start + jnp.asarray([0.002, 0.0]))  # a step from the start: the hover
    out = target(True, at=near, rule=glide)
    np.testing.assert_allclose(out.target_7[2], PRESS_Z + rules.APPROACH_HOVER, atol=1e-7)
    # At the start: the target is the start and the pen head's press goes through.
    there = low.at[:2].set(start + 0.001)
    out = target(True, at=there)
    np.testing.assert_allclose(out.target_7[:2], start, atol=1e-7)
    assert bool(out.pen_down)
    assert not bool(target(True, logit=-5.0, at=there).pen_down)  # the pen head decides
    # Not approaching, or the rule off: the prediction as it was.
    off = PlannerRules(lift_at_end=None, lead_on=None, approach=None)
    for out in (target(False), target(True, rule=off)):
        np.testing.assert_allclose(out.target_7[:2], pred[:2], atol=1e-7)
    with pytest.raises(ConfigError, match="pass start_xy_2"):
        rules.apply_rules(r, pred, jnp.float32(5.0), tip, jnp.bool_(False), jnp.bool_(True),
                          PRESS, None, AIR)  # fmt: skip
