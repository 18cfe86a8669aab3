"""The glyph glimpse (`ModelConfig.glimpse`): where the pen is over the glyph, and what it sees."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.policy import model, normalize, strokes
from calligrax.policy.inputs import Batch, Observation
from calligrax.task import glyphs

NORM = normalize.Normalization(
    pose_mean_3=jnp.asarray([0.41, 0.01, 0.05], jnp.float32),
    pose_std_3=jnp.full(3, 0.025, jnp.float32),
    box_center_xy=(0.43, -0.01),
    box_size=0.12,
)
GLIMPSE = dataclasses.replace(TINY_MODEL, glimpse=True, glimpse_size=5, glimpse_dim=6)


def _world_pose_n(norm, xy_Nx2):
    n = len(xy_Nx2)
    world = np.concatenate([xy_Nx2, np.full((n, 1), 0.05), np.tile([1.0, 0, 0, 0], (n, 1))], 1)
    return normalize.pose_in(norm, jnp.asarray(world, jnp.float32))


def test_glyph_uv_inverts_the_writing_box():
    box = glyphs.WritingBox(center_xy=NORM.box_center_xy, size=NORM.box_size)
    kvg_Nx2 = np.array([[0.0, 0.0], [109.0, 0.0], [30.0, 80.0], [54.5, 54.5]])
    uv = normalize.glyph_uv(NORM, _world_pose_n(NORM, box.to_world(kvg_Nx2)))
    np.testing.assert_allclose(uv, kvg_Nx2 / 109.0, atol=1e-5)


def test_glimpse_sees_the_stroke_under_the_pen_and_moves_with_it():
    g = 64
    glyph = glyphs.load_glyph("一")
    image = jnp.asarray(strokes.guide_images("一", g, False, 1))
    cfg = dataclasses.replace(GLIMPSE, glyph_size=g, glimpse_size=9)
    mid_uv = jnp.asarray(glyph.strokes[0].points_Nx2[len(glyph.strokes[0].points_Nx2) // 2] / 109)
    on = model.glimpse_samples(cfg, image, mid_uv[None])[0]
    assert on.shape == (9, 9)
    assert float(on[4, 4]) > 0.5  # the centre is on the stroke
    off = model.glimpse_samples(cfg, image, jnp.asarray([[0.02, 0.02]]))[0]
    assert float(off.max()) < 0.05  # the box's corner is blank, off the glyph is 0
    # The pen 2 glyph pixels lower (towards the character's bottom): the stroke is 2 rows up.
    down = model.glimpse_samples(cfg, image, (mid_uv + jnp.asarray([0.0, 2.0 / g]))[None])[0]
    np.testing.assert_allclose(down[:-2], on[2:], atol=1e-5)


def test_policy_step_equals_policy_apply_with_the_glimpse():
    cfg = GLIMPSE
    params = model.init_policy(jax.random.key(0), cfg)
    assert params["glimpse_encoder"]["dense_0"]["w"].shape[0] == 25
    rng = np.random.default_rng(0)
    w, s = cfg.window, cfg.image_size
    obs = Observation(
        image_HxWx3=jnp.asarray(rng.uniform(size=(w, s, s, 3)), jnp.float32),
        pose_7=_world_pose_n(NORM, np.array([0.42, 0.0]) + 0.03 * rng.normal(size=(w, 2))),
        glyph_GxG=jnp.broadcast_to(jnp.asarray(rng.uniform(size=(8, 8)), jnp.float32), (w, 8, 8)),
        time=jnp.arange(w, dtype=jnp.float32) / 10,
    )
    obs = dataclasses.replace(obs, pen_uv_2=normalize.glyph_uv(NORM, obs.pose_7))

    def step(state, o):
        pose, _, state = model.policy_step(params, cfg, state, o)
        return state, pose

    poses = jax.lax.scan(step, model.init_window_state(cfg), obs)[1]
    batch = Batch(
        image_BxTxHxWx3=obs.image_HxWx3[None],
        pose_BxTx7=obs.pose_7[None],
        glyph_BxGxG=obs.glyph_GxG[:1],
        time_BxT=obs.time[None],
        pen_uv_Bx2=obs.pen_uv_2[-1:],
    )
    out = model.policy_apply(params, cfg, batch, None, False)
    want = geometry.canonicalize_pose(out["next_pose_Bx7"][0])
    np.testing.assert_allclose(poses[-1], want, atol=2e-5)
    with pytest.raises(ConfigError, match="pen_uv"):
        model.policy_apply(params, cfg, dataclasses.replace(batch, pen_uv_Bx2=None), None, False)


def test_policy_step_equals_policy_apply_with_the_aim():
    cfg = dataclasses.replace(GLIMPSE, stroke_guide=True, glimpse_ahead=12.0, aim=True)
    params = model.init_policy(jax.random.key(0), cfg)
    rng = np.random.default_rng(1)
    w, s = cfg.window, cfg.image_size
    glyph = jnp.broadcast_to(jnp.asarray(rng.uniform(size=(8, 8)), jnp.float32), (w, 8, 8))
    pose = _world_pose_n(NORM, np.array([0.42, 0.0]) + 0.03 * rng.normal(size=(w, 2)))
    obs = Observation(
        image_HxWx3=jnp.asarray(rng.uniform(size=(w, s, s, 3)), jnp.float32), pose_7=pose,
        glyph_GxG=glyph, time=jnp.arange(w, dtype=jnp.float32) / 10,
        pen_uv_2=normalize.glyph_uv(NORM, pose), glimpse_GxG=glyph,
        aim_3=jnp.asarray(rng.normal(size=(w, 3)), jnp.float32),
    )  # fmt: skip

    def step(state, o):
        pose, _, state = model.policy_step(params, cfg, state, o)
        return state, pose

    poses = jax.lax.scan(step, model.init_window_state(cfg), obs)[1]
    batch = Batch(
        image_BxTxHxWx3=obs.image_HxWx3[None], pose_BxTx7=obs.pose_7[None],
        glyph_BxGxG=glyph[:1], time_BxT=obs.time[None], pen_uv_Bx2=obs.pen_uv_2[-1:],
        glimpse_BxGxG=glyph[:1], aim_Bx3=obs.aim_3[-1:],
    )  # fmt: skip
    out = model.policy_apply(params, cfg, batch, None, False)
    np.testing.assert_allclose(
        poses[-1], geometry.canonicalize_pose(out["next_pose_Bx7"][0]), atol=2e-5
    )
    other = dataclasses.replace(batch, aim_Bx3=batch.aim_Bx3 + 1.0)
    assert not np.allclose(model.policy_apply(params, cfg, other, None, False)["pen_logit_B"],
                           out["pen_logit_B"])  # fmt: skip
    with pytest.raises(ConfigError, match="aim"):
        model.policy_apply(params, cfg, dataclasses.replace(batch, aim_Bx3=None), None, False)
    with pytest.raises(ConfigError, match="glimpse_ahead"):
        dataclasses.replace(cfg, glimpse_ahead=0.0)


def test_glimpse_needs_the_pose_skip_and_a_positive_stride():
    with pytest.raises(ConfigError, match="pose_skip"):
        dataclasses.replace(GLIMPSE, pose_skip=False)
    with pytest.raises(ConfigError, match="glimpse_stride"):
        dataclasses.replace(GLIMPSE, glimpse_stride=0.0)


def test_normalization_keeps_the_box_and_reads_old_checkpoints():
    back = normalize.Normalization.from_dict(NORM.to_dict())
    assert (back.box_center_xy, back.box_size) == (NORM.box_center_xy, NORM.box_size)
    old = {k: v for k, v in NORM.to_dict().items() if not k.startswith("box")}
    default = normalize.Normalization.from_dict(old)
    box = glyphs.WritingBox()
    assert (default.box_center_xy, default.box_size) == (box.center_xy, box.size)


def test_the_glimpse_looks_only_near_the_paper():
    norm = dataclasses.replace(NORM, press_z=-0.0015)
    low = _world_pose_n(norm, np.array([[0.42, 0.0], [0.42, 0.0]]))
    high = low.at[1, 2].set((0.05 - norm.pose_mean_3[2]) / norm.pose_std_3[2])  # 5 cm up
    low = low.at[0, 2].set((0.01 - norm.pose_mean_3[2]) / norm.pose_std_3[2])  # 1 cm up
    uv = normalize.glimpse_uv(norm, jnp.stack([low[0], high[1]]))
    np.testing.assert_allclose(uv[0], normalize.glyph_uv(norm, low[0]), atol=1e-6)
    patch = model.glimpse_samples(GLIMPSE, jnp.ones((2, 8, 8)), uv)
    assert float(patch[0].min()) > 0.99 and float(patch[1].max()) == 0.0  # high: sees nothing
    # Without a known press height the glimpse always looks.
    np.testing.assert_allclose(normalize.glimpse_uv(NORM, high), normalize.glyph_uv(NORM, high))
