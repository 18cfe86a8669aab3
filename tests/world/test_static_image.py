"""The episode's camera images (`world.static_image`): the static scene traced once, the arm
each step, equal to the reference `render` without shadows."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from render_scene import CFG, LIGHT, H, W, jit_kinematics, jit_render, load_scene, pen_to

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax starts)
from calligrax.errors import ConfigError
from calligrax.world import perturb, render, static_image
from calligrax.world import scene as world_scene


@pytest.fixture(scope="module")
def scene():
    return load_scene()


FLAT = dataclasses.replace(CFG, shadows=False)  # what the engine renders
_prepare = jax.jit(static_image.prepare_static, static_argnames=("cam_id", "ids", "cfg"))
_render_moving = jax.jit(static_image.render_moving, static_argnames=("cam_id", "ids", "cfg"))


def _random_canvas(key, shape=(300, 300)):
    """Ink of random strength on about 30 % of the texels."""
    key_mask, key_value = jax.random.split(key)
    mask = jax.random.uniform(key_mask, shape) > 0.7
    return jnp.where(mask, jax.random.uniform(key_value, shape), 0.0)


def test_render_moving_equals_render(scene):
    """The stick at three hinge angles for two perturbed seeds, on a random canvas."""
    model, _, mjx_model, mjx_data, ids = scene
    perts = jax.jit(perturb.sample_batch)(jnp.array([5, 6]), 1.0, 1.0, LIGHT)
    apply = jax.jit(perturb.apply_to_model, static_argnums=2)
    canvas = _random_canvas(jax.random.key(0))
    diffs, images = [], []
    for b in range(2):
        pert = jax.tree.map(lambda x, b=b: x[b], perts)
        m = apply(mjx_model, pert, ids)
        static = _prepare(m, jit_kinematics(m, mjx_data), pert.lighting, ids.camera, ids, FLAT)
        for hinge in (0.0, 0.8, 2.0):
            d = jit_kinematics(m, mjx_data.replace(qpos=jnp.array([hinge])))
            expected = np.asarray(jit_render(m, d, canvas, pert.lighting, ids.camera, ids, FLAT))
            image = _render_moving(m, d, canvas, pert.lighting, static, ids.camera, ids, FLAT)
            images.append(np.asarray(image))
            diffs.append(np.abs(images[-1].astype(int) - expected))
    diff_NxHxWx3 = np.stack(diffs)
    assert images[0].shape == (H, W, 3) and images[0].dtype == np.uint8
    assert diff_NxHxWx3.max() <= 1
    assert np.mean(np.any(diff_NxHxWx3 > 0, axis=-1)) < 0.01
    assert np.mean(images[0] != images[1]) > 0.001  # the stick moved


def test_prepare_static_refuses_moving_views(scene):
    _, _, mjx_model, mjx_data, ids = scene
    with pytest.raises(ConfigError, match="shadows"):
        static_image.prepare_static(mjx_model, mjx_data, LIGHT, ids.camera, ids, CFG)
    xml = """<mujoco><worldbody><body><joint type="hinge"/><geom size="0.1"/>
      <camera name="wrist"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    mjx_model = mjx.put_model(model)
    with pytest.raises(ConfigError, match="camera 0 moves"):
        static_image.prepare_static(mjx_model, mjx.make_data(mjx_model), LIGHT, 0, ids, FLAT)


@pytest.mark.slow
def test_render_moving_equals_render_real_scene():
    """8 seeds vmapped as in the engine, 4 nominal and 4 perturbed: the arm near home on the
    even ones, the pen anywhere over the paper on the odd ones; random canvases."""
    model = world_scene.load_model()
    ids = world_scene.scene_ids(model)
    mjx_model = mjx.put_model(model)
    cfg = render.RenderConfig(shadows=False)
    rng = np.random.default_rng(0)
    sample = jax.jit(perturb.sample_batch)
    nominal = render.nominal_lighting(model)
    perts = jax.tree.map(
        lambda *x: jnp.concatenate(x),
        sample(jnp.arange(4), 0.0, 0.0, nominal),
        sample(jnp.arange(4, 8), 1.0, 1.0, nominal),
    )
    models = jax.jit(perturb.apply_to_batch, static_argnums=2)(mjx_model, perts, ids)
    qpos_Bx7 = np.array(perturb.initial_qpos(world_scene.HOME_QPOS, perts))
    qpos_Bx7[::2] += rng.normal(0.0, 0.1, (4, 7))
    data = mujoco.MjData(model)
    for b in range(1, 8, 2):  # the pen tip up to 5 cm off the paper centre, 2 cm above it
        offset_3 = np.r_[rng.uniform(-0.05, 0.05, 2), rng.uniform(0.0, 0.02)]
        data.qpos[:7], data.qpos[7] = world_scene.HOME_QPOS, 0.0
        pen_to(model, data, ids, world_scene.PAPER_CENTER + offset_3)
        qpos_Bx7[b] = data.qpos[:7]
    axes = perturb.model_axes(mjx_model)
    data0 = mjx.make_data(mjx_model)
    datas = jax.jit(
        jax.vmap(
            lambda m, q: render.kinematics(m, data0.replace(qpos=jnp.append(q, 0.0))),
            in_axes=(axes, 0),
        )
    )(models, jnp.asarray(qpos_Bx7, jnp.float32))
    canvas_BxHxW = jax.vmap(_random_canvas)(jax.random.split(jax.random.key(2), 8))
    reference = jax.jit(
        jax.vmap(
            lambda m, d, c, light: render.render(m, d, c, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0, 0),
        )
    )
    statics = jax.jit(
        jax.vmap(
            lambda m, d, light: static_image.prepare_static(m, d, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0),
        )
    )(models, datas, perts.lighting)
    moving = jax.jit(
        jax.vmap(
            lambda m, d, c, light, s: static_image.render_moving(
                m, d, c, light, s, ids.camera, ids, cfg
            ),
            in_axes=(axes, 0, 0, 0, 0),
        )
    )
    expected = np.asarray(reference(models, datas, canvas_BxHxW, perts.lighting)).astype(int)
    images = np.asarray(moving(models, datas, canvas_BxHxW, perts.lighting, statics))
    diff_BxHxWx3 = np.abs(images.astype(int) - expected)
    assert diff_BxHxWx3.max() <= 1
    assert np.mean(np.any(diff_BxHxWx3 > 0, axis=-1)) < 0.01
    # The pen is in view where it writes: dark pixels that no static pixel has.
    static_rgb = np.asarray(statics.rgb_Px3).reshape(8, 64, 64, 3)
    pen = np.all(images[1::2] < 60, axis=-1) & np.all(static_rgb[1::2] > 0.3, axis=-1)
    assert np.all(pen.sum(axis=(1, 2)) > 10)
