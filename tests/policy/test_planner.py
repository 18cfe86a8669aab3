"""The learned policy as an engine planner (calligrax.policy.planner), with a tiny random model.

References: `model.policy_step` on an observation normalized by hand here (NumPy), the safety
box computed by hand from the paper's nominal placement, and the raw glyph rendering.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import PLAIN_RULES, WHOLE_GLYPH, WHOLE_GLYPH_RULES, random_params

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.policy import model, normalize, rules, strokes
from calligrax.policy import planner as policy_planner
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Observation
from calligrax.policy.rules import PlannerRules
from calligrax.task import glyphs
from calligrax.world import engine as world_engine
from calligrax.world import render, scene

HZ = 20.0
B = 3
CFG = ModelConfig(
    image_size=16,
    channels=(4, 8),
    fpn_channels=4,
    glyph_size=16,
    glyph_channels=(4, 8),
    glyph_dim=8,
    encoder_hidden=16,
    latent_dim=8,
    lstm_hidden=8,
    decoder_hidden=16,
    window=3,
    **WHOLE_GLYPH,
)
MEAN_3 = np.array([0.42, 0.0, 0.01], np.float32)
STD_3 = np.array([0.04, 0.05, 0.008], np.float32)
NORM = normalize.Normalization(pose_mean_3=jnp.asarray(MEAN_3), pose_std_3=jnp.asarray(STD_3))
# The box by hand: paper centre (0.42, 0, 0.0005), half side 0.075 + 0.02 margin, z -4/+60 mm.
LO_3 = np.array([0.325, -0.095, -0.0035], np.float32)
HI_3 = np.array([0.515, 0.095, 0.0605], np.float32)


@pytest.fixture(scope="module")
def params():
    """Random params of CFG (`_random_params`)."""
    return random_params(CFG)


@jax.jit
def _run(params, state, obs):
    """The planner vmapped over seeds, params as an argument: one compile for every variant."""
    return jax.vmap(policy_planner.make_planner(params, CFG, NORM, HZ, rules=WHOLE_GLYPH_RULES))(
        state, obs
    )


def _observations(step: int, pose_Bx7=None) -> world_engine.Observation:
    rng = np.random.default_rng(step)
    if pose_Bx7 is None:
        tip = np.array([0.40, 0.01, 0.02]) + rng.uniform(-0.02, 0.02, (B, 3))
        quat = np.array([1.0, 0.05, -0.03, 0.02]) + rng.normal(0, 0.02, (B, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        pose_Bx7 = np.concatenate([tip, quat], axis=1)
    return world_engine.Observation(
        image_HxWx3=jnp.asarray(rng.integers(0, 256, (B, 16, 16, 3), dtype=np.uint8)),
        pose_7=jnp.asarray(pose_Bx7, jnp.float32),
        compression=jnp.zeros(B, jnp.float32),  # the pen in the air
        step=jnp.full((B,), step, jnp.int32),
    )


def _guides_BxSxGxG() -> np.ndarray:
    return np.stack([policy_planner.guide_stack(CFG, c)[0] for c in "一人永"])


def _with_head_bias(params, head, bias):
    """Params whose `head` ("pose_decoder", "pen_decoder") outputs exactly `bias` (its last
    layer's weights zeroed)."""
    dec = dict(params[head])
    last = f"dense_{len(dec) - 1}"
    dec[last] = {"w": jnp.zeros_like(dec[last]["w"]), "b": jnp.asarray(bias, jnp.float32)}
    return {**params, head: dec}


def _with_pose_bias(params, bias_7):
    """Params whose pose head outputs exactly `bias_7`."""
    return _with_head_bias(params, "pose_decoder", bias_7)


PRESS_Z = -0.001
PRESS_COMPRESSION = 0.0015
NORM_PRESS = dataclasses.replace(NORM, press_z=PRESS_Z, press_compression=PRESS_COMPRESSION)


GUIDED = dataclasses.replace(CFG, stroke_guide=True, glimpse=True, glimpse_size=4,
                             glimpse_stride=0.25, glimpse_dim=8, glimpse_ahead=12.0)  # fmt: skip
"""A stroke-guided policy that tracks the progress, as the rules on strokes need."""


def _guided_inputs() -> list[np.ndarray]:
    """GUIDED's per-stroke inputs for 一人永 in 6 slots: guides, along, paths, lengths (B first)."""
    stacks = [policy_planner.guide_stack(GUIDED, c, 6) for c in "一人永"]
    return [np.stack([stack[k] for stack in stacks]) for k in range(4)]


def _guided_planner(params, rules):
    """The batched, jitted planner of a GUIDED policy under `rules`."""
    return jax.jit(jax.vmap(policy_planner.make_planner(params, GUIDED, NORM_PRESS, HZ,
                                                        rules=rules)))  # fmt: skip


def _first_starts(inputs) -> np.ndarray:
    """Each character's first stroke's start, (B, 2) world x-y."""
    paths, lengths = inputs[2], inputs[3]
    return np.stack([policy_planner.stroke_start(paths[b, 0], lengths[b, 0], NORM_PRESS)
                     for b in range(B)])  # fmt: skip


@jax.jit
def _run_press(params, state, obs):
    """`_run` with a known press height, so the pen-head rules apply."""
    return jax.vmap(policy_planner.make_planner(params, CFG, NORM_PRESS, HZ, rules=PLAIN_RULES))(
        state, obs
    )


def _slerp_limited(from_4, to_4, max_angle):
    """NumPy reference of `geometry.limit_turn`: an exact slerp, w >= 0."""
    a, b = np.asarray(from_4, np.float64), np.asarray(to_4, np.float64)
    b = -b if a @ b < 0 else b
    half = np.arccos(min(1.0, a @ b))
    t = min(1.0, max_angle / max(2 * half, 1e-12))
    q = b if t == 1.0 else (np.sin((1 - t) * half) * a + np.sin(t * half) * b) / np.sin(half)
    return q if q[0] >= 0 else -q


def _about_z(deg):
    return np.array([np.cos(np.radians(deg) / 2), 0.0, 0.0, np.sin(np.radians(deg) / 2)])


def test_limit_turn_by_hand():
    limit = np.radians(3.3)
    # 10 deg about z from the identity: 3.3 deg of it, about z.
    got = np.asarray(
        geometry.limit_turn(jnp.asarray(_about_z(0)), jnp.asarray(_about_z(10)), limit)
    )
    np.testing.assert_allclose(got, _about_z(3.3), atol=2e-5)
    # From 20 deg to 10 deg (the other way), given as -q: 16.7 deg, w >= 0.
    got = geometry.limit_turn(jnp.asarray(_about_z(20)), jnp.asarray(-_about_z(10)), limit)
    np.testing.assert_allclose(np.asarray(got), _about_z(16.7), atol=2e-5)
    # Within the limit: the target itself.
    got = geometry.limit_turn(jnp.asarray(_about_z(0)), jnp.asarray(_about_z(2)), limit)
    np.testing.assert_allclose(np.asarray(got), _about_z(2), atol=1e-6)


def test_planner_equals_policy_step_on_hand_normalized_observation(params):
    planner = jax.jit(
        jax.vmap(policy_planner.make_planner(params, CFG, NORM, HZ, rules=WHOLE_GLYPH_RULES))
    )
    reference = jax.jit(jax.vmap(lambda s, o: model.policy_step(params, CFG, s, o)[::2]))
    guides = _guides_BxSxGxG()
    glyph = guides[:, 0]
    state = policy_planner.initial_state(CFG, guides)
    ref_window = state.window
    for step in range(4):
        obs = _observations(step)
        target_Bx7, state = planner(state, obs)
        pose = np.asarray(obs.pose_7)
        hand = Observation(
            image_HxWx3=jnp.asarray(np.asarray(obs.image_HxWx3, np.float32) / 255.0),
            pose_7=jnp.asarray(np.concatenate([(pose[:, :3] - MEAN_3) / STD_3, pose[:, 3:]], 1)),
            glyph_GxG=jnp.asarray(glyph),
            time=jnp.full((B,), step / HZ / 10.0, jnp.float32),
        )
        ref_n_Bx7, ref_window = reference(ref_window, hand)
        ref_n_Bx7 = np.asarray(ref_n_Bx7)
        quat_Bx4 = [
            _slerp_limited(p, q, np.radians(PlannerRules().max_turn_deg))
            for p, q in zip(pose[:, 3:], ref_n_Bx7[:, 3:])
        ]
        ref_Bx7 = np.concatenate([ref_n_Bx7[:, :3] * STD_3 + MEAN_3, np.stack(quat_Bx4)], 1)
        target_Bx7 = np.asarray(target_Bx7)
        # Inside the box (the random head barely moves the pen), so unclamped.
        assert np.all((ref_Bx7[:, :3] > LO_3) & (ref_Bx7[:, :3] < HI_3))
        np.testing.assert_allclose(target_Bx7, ref_Bx7, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(target_Bx7[:, 3:], axis=1), 1.0, atol=1e-5)
        assert np.all(target_Bx7[:, 3] >= 0) and np.all(np.isfinite(target_Bx7))
        np.testing.assert_array_equal(np.asarray(state.window.count), np.full(B, step + 1))
        np.testing.assert_allclose(state.window.mu_WxZ, ref_window.mu_WxZ, atol=1e-5)
    # The seeds' glyphs differ, so their predictions must too (the glyph reaches the policy).
    assert np.abs(target_Bx7[0] - target_Bx7[1]).max() > 1e-7


def test_first_step_fills_the_window_then_it_slides(params):
    state = policy_planner.initial_state(CFG, _guides_BxSxGxG())
    assert state.window.mu_WxZ.shape == (B, CFG.window, CFG.latent_dim)
    _, s1 = _run(params, state, _observations(0))
    mu1 = np.asarray(s1.window.mu_WxZ)
    np.testing.assert_array_equal(mu1, np.repeat(mu1[:, -1:], CFG.window, axis=1))
    _, s2 = _run(params, s1, _observations(1))
    mu2 = np.asarray(s2.window.mu_WxZ)
    np.testing.assert_array_equal(mu2[:, :-1], mu1[:, 1:])
    assert np.abs(mu2[:, -1] - mu1[:, -1]).max() > 1e-6


def test_safety_box_by_hand():
    lo, hi = rules.safety_bounds(PlannerRules(), scene.PAPER_CENTER, scene.PAPER_HALF)
    np.testing.assert_allclose(lo, LO_3, atol=1e-7)
    np.testing.assert_allclose(hi, HI_3, atol=1e-7)


def test_diverging_translation_is_clamped_to_the_box(params):
    # Residual head: next normalized translation = last + bias. +-1000 std is far outside.
    far = _with_pose_bias(params, [1000.0, -1000.0, -1000.0, -2.0, 0.0, 0.0, 0.0])
    obs = _observations(0)
    target_Bx7, _ = _run(far, policy_planner.initial_state(CFG, _guides_BxSxGxG()), obs)
    target_Bx7 = np.asarray(target_Bx7)
    np.testing.assert_allclose(target_Bx7[:, :3], np.tile([HI_3[0], LO_3[1], LO_3[2]], (B, 1)))
    # Quaternion (-2, 0, 0, 0) normalizes to -identity, the identity rotation: the target turns
    # from the measured orientation towards it on the short arc, by at most MAX_TURN, w >= 0.
    ident = np.array([1.0, 0, 0, 0])
    want = [
        _slerp_limited(q, -ident, np.radians(PlannerRules().max_turn_deg))
        for q in np.asarray(obs.pose_7)[:, 3:]
    ]
    np.testing.assert_allclose(target_Bx7[:, 3:], np.stack(want), atol=2e-5)


def test_box_grows_to_the_measured_tip_so_the_start_descends_instead_of_jumping(params):
    pose = np.tile([0.40, 0.0, 0.28, 1.0, 0.0, 0.0, 0.0], (B, 1))  # the home tip, 28 cm up
    for bias_z, want_z in ((1000.0, 0.28), (0.0, 0.28), (-1000.0, LO_3[2])):
        p = _with_pose_bias(params, [0.0, 0.0, bias_z, 1.0, 0.0, 0.0, 0.0])
        target, _ = _run(
            p, policy_planner.initial_state(CFG, _guides_BxSxGxG()), _observations(0, pose)
        )
        np.testing.assert_allclose(np.asarray(target)[:, 2], want_z, atol=1e-6)
        np.testing.assert_allclose(np.asarray(target)[:, :2], pose[:, :2], atol=1e-6)


def test_pen_head_presses_by_feel_only_where_it_says_so(params):
    press_z = PRESS_Z
    still = _with_pose_bias(params, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # next = last pose
    obs = _observations(1)
    pose = np.asarray(obs.pose_7).copy()
    pose[0, 2] = 0.0  # the first seed's pen on the paper, pressed 0.8 mm into its holder
    compression = np.zeros(B, np.float32)
    compression[0] = 0.0008
    obs = dataclasses.replace(obs, pose_7=jnp.asarray(pose), compression=jnp.asarray(compression))
    last_z = pose[:, 2]
    lifted_z = np.maximum(last_z, press_z + PLAIN_RULES.lift_above_press)  # "up": off the paper
    # Pressed, by hand (calligrax.task.press): touching, the felt surface z + c a_z minus the
    # demonstrations' compression; in the air, press_step below the measured tip.
    a_z = 1 - 2 * (pose[:, 4] ** 2 + pose[:, 5] ** 2)
    pressed_z = last_z - PlannerRules().press_step
    pressed_z[0] = last_z[0] + (compression[0] - PRESS_COMPRESSION) * a_z[0]
    # A height decoder that asks for 8 mm below the pen does not press deeper than that.
    sink = _with_pose_bias(params, [0.0, 0.0, -10.0, 1.0, 0.0, 0.0, 0.0])
    for model_p, logit, want_z in (
        (still, 5.0, pressed_z),
        (still, -5.0, lifted_z),
        (sink, 5.0, pressed_z),
    ):
        p = _with_head_bias(model_p, "pen_decoder", [logit])
        target, _ = _run_press(p, policy_planner.initial_state(CFG, _guides_BxSxGxG()), obs)
        np.testing.assert_allclose(np.asarray(target)[:, 2], want_z, atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(target)[:, :2], np.asarray(obs.pose_7)[:, :2], atol=1e-6
        )


def test_a_predicted_rise_lifts_the_pen_whatever_the_head_says(params):
    # Residual head: next z = last z + 0.1 * 10 normalized units = last + 8 mm (STD z 8 mm).
    rise = _with_pose_bias(params, [0.0, 0.0, 10.0, 1.0, 0.0, 0.0, 0.0])
    rise = _with_head_bias(rise, "pen_decoder", [5.0])  # "pressed"
    obs = _observations(1)
    target, _ = _run_press(rise, policy_planner.initial_state(CFG, _guides_BxSxGxG()), obs)
    np.testing.assert_allclose(
        np.asarray(target)[:, 2], np.asarray(obs.pose_7)[:, 2] + 0.008, atol=1e-5
    )


def test_non_finite_prediction_holds_the_measured_pose(params):
    nan = _with_pose_bias(params, [np.nan, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    obs = _observations(2)
    target, _ = _run(nan, policy_planner.initial_state(CFG, _guides_BxSxGxG()), obs)
    np.testing.assert_array_equal(np.asarray(target), np.asarray(obs.pose_7))


def test_wrong_sizes_and_rates_raise(params):
    with pytest.raises(ConfigError, match="image_size=16"):
        planner = jax.vmap(
            policy_planner.make_planner(params, CFG, NORM, HZ, rules=WHOLE_GLYPH_RULES)
        )
        bad = _observations(0)
        bad = world_engine.Observation(
            jnp.zeros((B, 24, 24, 3), jnp.uint8), bad.pose_7, bad.compression, bad.step
        )
        jax.jit(planner)(policy_planner.initial_state(CFG, _guides_BxSxGxG()), bad)
    with pytest.raises(ConfigError, match=r"\(B, S, 16, 16\)"):
        policy_planner.initial_state(CFG, np.zeros((B, 1, 32, 32), np.float32))
    with pytest.raises(ConfigError, match="takes 1 guide per seed, not 2"):
        policy_planner.initial_state(CFG, np.zeros((B, 2, 16, 16), np.float32))
    with pytest.raises(ConfigError, match="control_hz=0"):
        policy_planner.make_planner(params, CFG, NORM, 0.0)
    with pytest.raises(ConfigError, match="set rules.lift_at_end=none"):  # CFG tracks no progress
        policy_planner.make_planner(params, CFG, NORM, HZ, rules=PlannerRules(lift_at_end=20))
    with pytest.raises(ConfigError, match="set rules.lead_on=none"):
        policy_planner.make_planner(
            params, CFG, NORM, HZ, rules=PlannerRules(lift_at_end=None, approach=None)
        )
    with pytest.raises(ConfigError, match="set rules.approach=none"):
        policy_planner.make_planner(
            params, CFG, NORM, HZ, rules=PlannerRules(lift_at_end=None, lead_on=None, approach=30)
        )


def test_glyph_image_is_ink_one_on_zero():
    (g,), *_ = policy_planner.guide_stack(dataclasses.replace(CFG, glyph_size=32), "一")
    assert g.shape == (32, 32) and g.dtype == np.float32
    assert g.min() >= 0.0 and g.max() <= 1.0 and g.max() > 0.9
    # Inverse of the raw rendering (dark ink 0 on white 255).
    raw = glyphs.render_reference(glyphs.load_glyph("一"), 32)
    np.testing.assert_allclose(g, 1.0 - raw / 255.0, atol=1e-6)
    # 一 is one horizontal stroke: its ink lies in a band of rows and spans most columns.
    rows = np.flatnonzero(g.max(axis=1) > 0.5)
    cols = np.flatnonzero(g.max(axis=0) > 0.5)
    assert rows.max() - rows.min() <= 6 and cols.max() - cols.min() >= 20


@pytest.mark.slow
def test_random_policy_plugs_into_the_engine(params):

    engine = world_engine.Engine(
        scene.load_model(),
        world_engine.RolloutConfig(chunk=5, render=render.RenderConfig(16, 16, shadows=False)),
    )
    planner = policy_planner.make_planner(
        params, CFG, NORM, engine.cfg.control_hz, rules=WHOLE_GLYPH_RULES
    )
    state = policy_planner.initial_state(CFG, _guides_BxSxGxG()[:2])
    out = engine.rollout(planner, state, engine.perturbations([0, 1], 0.0, 1.0), 6)
    assert out.target_BxTx7.shape == (2, 6, 7) and out.image_BxTxHxWx3.shape == (2, 6, 16, 16, 3)
    assert np.all(np.isfinite(out.pose_BxTx7)) and np.all(np.isfinite(out.target_BxTx7))
    np.testing.assert_allclose(np.linalg.norm(out.target_BxTx7[..., 3:], axis=-1), 1.0, atol=1e-5)
    tip, target = out.pose_BxTx7[:, :-1, :3], out.target_BxTx7[:, 1:, :3]
    assert np.all(target >= np.minimum(LO_3, tip) - 1e-6)
    assert np.all(target <= np.maximum(HI_3, tip) + 1e-6)

    # Another checkpoint of the same config reuses the compiled step, its parameters traced...
    compiled = engine._compiled[1]._cache_size()
    other = policy_planner.make_planner(
        random_params(CFG, seed=1), CFG, NORM, engine.cfg.control_hz, rules=WHOLE_GLYPH_RULES
    )
    pert = engine.perturbations([0, 1], 0.0, 1.0)
    out_other = engine.rollout(other, state, pert, 6)
    assert engine._compiled[1]._cache_size() == compiled
    assert not np.allclose(out_other.target_BxTx7[:, 1:], out.target_BxTx7[:, 1:])
    # ... and the first one's rollout is still its own, step for step.
    again = engine.rollout(planner, state, pert, 6)
    np.testing.assert_array_equal(again.target_BxTx7, out.target_BxTx7)
    # Other rules are another function: one more compilation.
    engine.rollout(
        policy_planner.make_planner(params, CFG, NORM, engine.cfg.control_hz, rules=PLAIN_RULES),
        state, pert, 6,
    )  # fmt: skip
    assert engine._compiled[1]._cache_size() == compiled + 1


@pytest.mark.parametrize("ahead, aim", [(0.0, False), (12.0, False), (12.0, True)])
def test_stroke_guided_planner_counts_its_own_presses_and_shows_that_stroke(ahead, aim):
    cfg = dataclasses.replace(
        CFG,
        stroke_guide=True,
        glimpse=True,
        glimpse_size=4,
        glimpse_stride=0.25,  # samples 0.8 to 2.3 mm from the pen
        glimpse_dim=8,
        glimpse_ahead=ahead,
        aim=aim,
    )
    params = random_params(cfg)
    # The pose head keeps its random weights (its xy depends on the guide) but sinks in z, so
    # no "rise" overrides the forced pen head.
    dec = dict(params["pose_decoder"])
    last = f"dense_{len(dec) - 1}"
    # Its last layer at full scale (not init's 0.01), so that the glimpse moves the target.
    dec[last] = {"w": 100.0 * dec[last]["w"], "b": dec[last]["b"].at[2].set(-10.0)}
    sinking = {**params, "pose_decoder": dec}
    down, up = (_with_head_bias(sinking, "pen_decoder", [v]) for v in (10.0, -10.0))
    forced = [0, 1, 1, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 0, 0, 0, 0]  # a 1-step blip at 9
    # No progress: no lift at the end. The forced presses begin away from the strokes' starts,
    # which the press near the start would lead there first.
    rules = PlannerRules(press_near_start=False) if ahead else WHOLE_GLYPH_RULES
    slots = 6
    stacks = [policy_planner.guide_stack(cfg, c, slots) for c in "一人永"]
    guides = np.stack([stack[0] for stack in stacks])
    # Ink everywhere, so that a glimpse of the wrong part of the guide shows.
    guides = 0.5 + 0.5 * guides
    planner = jax.jit(
        lambda p, s, o: jax.vmap(policy_planner.make_planner(p, cfg, NORM_PRESS, HZ, rules=rules))(
            s, o
        )
    )
    reference = jax.jit(jax.vmap(lambda s, o: model.policy_step(sinking, cfg, s, o)[::2]))
    # Every stroke's path is the pen's own line below (u = 0.5 - 0.1 b, v from 0.72 down),
    # and "along" grows the same way over the whole image, so the progress selects rows.
    g = cfg.glyph_size
    m = strokes.PATH_POINTS
    v_M = np.linspace(0.72, 0.40, m)
    paths = np.zeros((B, slots, m, 2), np.float32)
    for b in range(B):
        paths[b, :, :, 0], paths[b, :, :, 1] = 0.5 - 0.1 * b, v_M
    lengths = np.full((B, slots), 0.32 * glyphs.KANJIVG_SIZE, np.float32)
    v_px = (np.arange(g) + 0.5) / g
    along = np.broadcast_to(((0.72 - v_px) * glyphs.KANJIVG_SIZE)[:, None], (B, slots, g, g))
    if ahead:
        with pytest.raises(ConfigError, match="needs the strokes' paths"):
            policy_planner.initial_state(cfg, guides)
    state = policy_planner.initial_state(cfg, guides, along, paths, lengths)
    progress_B = np.zeros(B)
    moved = 0.0
    ref_window = state.window
    flags = [False]  # the clock sees the press that produced the frame: the last decision
    uv_by_step = []  # the tip over the glyph at each step, by hand
    quat = np.array([1.0, 0.05, -0.03, 0.02]) / np.linalg.norm([1.0, 0.05, -0.03, 0.02])
    for step, d in enumerate(forced):
        # Low over the box (the glimpse looks), 1.2 mm a step: the last tips are beside the pen.
        tip = np.array([[0.40 + 0.0012 * step, 0.01 * b, 0.012] for b in range(B)])
        obs = _observations(step, np.concatenate([tip, np.tile(quat, (B, 1))], 1))
        target, state = planner(down if d else up, state, obs)
        flags.append(bool(np.asarray(state.pen_down)[0]))
        assert np.all(np.asarray(state.pen_down) == bool(d))
        clock = strokes.count_strokes(flags[: step + 1])
        index, start = clock.index[step], clock.start_step[step]
        slot = min(index, slots - 1)
        np.testing.assert_array_equal(state.clock.index, index)
        np.testing.assert_array_equal(state.clock.start_step, start)
        pose = np.asarray(obs.pose_7)
        pose_n = jnp.asarray(np.concatenate([(pose[:, :3] - MEAN_3) / STD_3, pose[:, 3:]], 1))
        uv_by_step.append(np.stack([0.5 - pose[:, 1] / 0.1, 0.5 - (pose[:, 0] - 0.42) / 0.1], 1))
        # Without glimpse_ahead the glimpse samples the guide itself.
        glimpse_B = guides[:, slot]
        # The progress by hand: 0 at the turn's start; a pressed tip moves it to the nearest
        # path point within 6 units, between it and 6 units ahead.
        if clock.start_step[step] == step:
            progress_B[:] = 0.0
        arc_M = np.linspace(0, 1, m) * lengths[0, 0]
        for b in range(B):
            d = np.linalg.norm((paths[b, slot] - uv_by_step[-1][b]) * glyphs.KANJIVG_SIZE, axis=1)
            ok = (d <= 6) & (arc_M >= progress_B[b]) & (arc_M <= progress_B[b] + 6)
            if flags[step] and ok.any():
                progress_B[b] = max(progress_B[b], arc_M[np.argmin(np.where(ok, d, np.inf))])
        if ahead:
            keep = (along[:, slot] >= progress_B[:, None, None] - 1) & (
                along[:, slot] <= progress_B[:, None, None] + ahead
            )
            glimpse_B = guides[:, slot] * keep
        aim_B = None
        if aim:  # 4 x (the path's point at the progress - the tip), then 1
            point_Bx2 = np.stack(
                [0.5 - 0.1 * np.arange(B), 0.72 - 0.32 * progress_B / lengths[:, 0]], 1
            )
            aim_B = np.concatenate([4.0 * (point_Bx2 - uv_by_step[-1]), np.ones((B, 1))], 1)
            aim_B = jnp.asarray(aim_B, jnp.float32)
        hand = Observation(
            image_HxWx3=jnp.asarray(np.asarray(obs.image_HxWx3, np.float32) / 255.0),
            pose_7=pose_n,
            glyph_GxG=jnp.asarray(guides[:, slot]),
            pen_uv_2=normalize.glimpse_uv(NORM_PRESS, pose_n),
            glimpse_GxG=jnp.asarray(glimpse_B, jnp.float32),
            time=jnp.full((B,), (step - start) / HZ / 10.0, jnp.float32),
            aim_3=aim_B,
        )
        want, ref_window = reference(ref_window, hand)
        got_xy = np.asarray(target)[:, :2]
        np.testing.assert_allclose(got_xy, normalize.pose_out(NORM, want)[:, :2], atol=2e-5)
        np.testing.assert_allclose(state.progress, progress_B, atol=1e-4)
        moved = max(moved, progress_B.max())
    # Two strokes counted (the first from frame 8, the blip ignored, the second ends at 19).
    assert int(np.asarray(state.clock.index)[0]) == 2
    assert moved > 5  # the progress did move (it is back to 0 at the last turn)


def test_after_a_lift_the_pen_rises_before_it_presses_again(params):
    still = _with_pose_bias(params, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # next = last pose
    down, up = (_with_head_bias(still, "pen_decoder", [v]) for v in (5.0, -5.0))
    low = _observations(1)
    pose = np.asarray(low.pose_7).copy()
    pose[:, 2] = PRESS_Z + 0.002  # 2 mm above the press height: low, near the paper
    low = dataclasses.replace(low, pose_7=jnp.asarray(pose))
    pressed = dataclasses.replace(
        policy_planner.initial_state(CFG, _guides_BxSxGxG()), pen_down=jnp.ones(B, bool)
    )
    # A lift from a press: the pen must now rise; the head's "down" at the low pen is refused
    # and the up target is held above RISE_BEFORE_PRESS.
    _, lifted = _run_press(up, pressed, low)
    assert not np.any(lifted.risen) and not np.any(lifted.pen_down)
    target, state = _run_press(down, lifted, low)
    assert not np.any(state.pen_down)
    np.testing.assert_allclose(
        np.asarray(target)[:, 2], PRESS_Z + PLAIN_RULES.rise_before_press + 0.001, atol=1e-6
    )
    # Once the tip has been up there, the head's "down" presses again.
    high = dataclasses.replace(low, pose_7=low.pose_7.at[:, 2].set(PRESS_Z + 0.0065))
    target, state = _run_press(down, state, high)
    assert np.all(state.risen) and np.all(state.pen_down)
    np.testing.assert_allclose(
        np.asarray(target)[:, 2], PRESS_Z + 0.0065 - PlannerRules().press_step, atol=1e-6
    )
    # A press that continues is never refused (no lift in between).
    target, state = _run_press(down, pressed, low)
    assert np.all(state.pen_down)


def test_the_lead_point_is_the_stroke_point_ahead_in_the_writing_box():
    # A straight stroke along u at v = 0.3, from u = 0.2 to 0.8: 65.4 KanjiVG units long.
    m = 33
    path = np.stack([np.linspace(0.2, 0.8, m), np.full(m, 0.3)], axis=-1).astype(np.float32)
    length = jnp.float32(0.6 * glyphs.KANJIVG_SIZE)
    center, size = (0.42, 0.01), 0.1
    norm = normalize.Normalization(
        pose_mean_3=jnp.zeros(3), pose_std_3=jnp.ones(3), box_center_xy=center, box_size=size
    )
    point = jax.jit(policy_planner.lead_point)
    for progress, u_want in ((0.0, 0.2 + 3.0 / 109), (10.0, 0.2 + 13.0 / 109), (64.0, 0.8)):
        xy = np.asarray(point(jnp.asarray(path), length, jnp.float32(progress), norm))
        # By hand, from glyphs.WritingBox: x = cx + (0.5 - v) size, y = cy + (0.5 - u) size.
        np.testing.assert_allclose(xy, [0.42 + 0.2 * size, 0.01 + (0.5 - u_want) * size],
                                   atol=1e-6)  # fmt: skip
        # And back: the planner's own glyph (u, v) of that point (normalize.glyph_uv).
        pose_7 = jnp.asarray([*xy, 0.0, 1.0, 0.0, 0.0, 0.0], jnp.float32)
        uv = normalize.glyph_uv(norm, normalize.pose_in(norm, pose_7))
        np.testing.assert_allclose(uv, [u_want, 0.3], atol=1e-5)
    # The approach's goal is the stroke's start, u = 0.2.
    start = np.asarray(jax.jit(policy_planner.stroke_start)(jnp.asarray(path), length, norm))
    np.testing.assert_allclose(start, [0.42 + 0.2 * size, 0.01 + 0.3 * size], atol=1e-6)


def test_a_pen_left_up_is_led_to_its_due_strokes_start():
    params = _with_head_bias(random_params(GUIDED), "pen_decoder", [-10.0])  # never presses
    inputs = _guided_inputs()
    state = policy_planner.initial_state(GUIDED, *inputs)
    starts = _first_starts(inputs)
    led = _guided_planner(params, PlannerRules(approach=2))
    free = _guided_planner(params, PlannerRules())
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    tip = np.array([[0.40, 0.01 * b, 0.012] for b in range(B)])
    obs_pose = np.concatenate([tip, np.tile(quat, (B, 1))], 1)
    first = rules.APPROACH_FIRST - 4
    for step in range(first, first + 8):
        obs = _observations(step, obs_pose)
        target, next_state = led(state, obs)
        target_free, _ = free(state, obs)
        if step < rules.APPROACH_FIRST:  # up 2 steps or more, but too early
            np.testing.assert_allclose(target, target_free, atol=1e-6)
        else:  # towards stroke 0's start, APPROACH_STEP at a time
            move = np.asarray(target)[:, :2] - tip[:, :2]
            np.testing.assert_allclose(np.linalg.norm(move, axis=1), rules.APPROACH_STEP,
                                       rtol=1e-4)  # fmt: skip
            to = starts - tip[:, :2]
            cos = (
                np.sum(move * to, axis=1)
                / np.linalg.norm(move, axis=1)
                / np.linalg.norm(to, axis=1)
            )
            np.testing.assert_allclose(cos, 1.0, atol=1e-5)
        assert not np.any(np.asarray(next_state.pen_down))
        state = next_state


def test_the_lift_at_a_strokes_end_is_held_until_the_turn_with_lift_until_turn():
    params = _with_head_bias(random_params(GUIDED), "pen_decoder", [10.0])  # always presses
    inputs = _guided_inputs()
    # Lifted at stroke 0's end after lift_at_end = 20 pressed steps there.
    state = dataclasses.replace(
        policy_planner.initial_state(GUIDED, *inputs),
        progress=jnp.asarray(inputs[3][:, 0]),
        end_steps=jnp.full(B, 20, jnp.int32),
        pen_down=jnp.zeros(B, bool),
    )
    obs = _observations(150)
    for hold, want in ((True, 21), (False, 0)):
        planner = _guided_planner(params, PlannerRules(approach=None, lift_until_turn=hold))
        _, next_state = planner(state, obs)
        np.testing.assert_array_equal(np.asarray(next_state.end_steps), want)
        # Held, the pen head's press is refused; not held, it presses again at once.
        np.testing.assert_array_equal(np.asarray(next_state.pen_down), not hold)


def test_a_press_begun_in_the_air_far_from_the_due_strokes_start_is_led_there_first():
    params = _with_head_bias(random_params(GUIDED), "pen_decoder", [10.0])  # always presses
    inputs = _guided_inputs()
    state = policy_planner.initial_state(GUIDED, *inputs)
    starts = _first_starts(inputs)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    tip = np.array([[0.40, 0.01 * b, 0.012] for b in range(B)])  # 12 mm up, centimetres off
    obs = _observations(50, np.concatenate([tip, np.tile(quat, (B, 1))], 1))  # before FIRST
    for near in (True, False):
        target, next_state = _guided_planner(params, PlannerRules(press_near_start=near))(
            state, obs
        )
        # Led: no press, APPROACH_STEP towards the start; else the pen head's press goes through.
        np.testing.assert_array_equal(np.asarray(next_state.pen_down), not near)
        if near:
            move = np.asarray(target)[:, :2] - tip[:, :2]
            np.testing.assert_allclose(np.linalg.norm(move, axis=1), rules.APPROACH_STEP,
                                       rtol=1e-4)  # fmt: skip
            to = starts - tip[:, :2]
            cos = np.sum(move * to, 1) / np.linalg.norm(move, axis=1) / np.linalg.norm(to, axis=1)
            np.testing.assert_allclose(cos, 1.0, atol=1e-5)
