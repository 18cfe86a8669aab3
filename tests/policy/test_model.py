"""The policy network of calligrax.policy.model: shapes, modes, the online window, overfitting."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import TINY_MODEL

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.policy import loss, model, nn
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Batch, Observation

TINY = TINY_MODEL


def make_batch(seed, cfg, b=2):
    """A random batch (NumPy RNG: no XLA compile per shape) with unit quaternions."""
    rng = np.random.default_rng(seed)
    t, s = cfg.window, cfg.image_size

    def unit(q):
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    pose = np.concatenate([rng.normal(size=(b, t, 3)), unit(rng.normal(size=(b, t, 4)))], -1)
    next_pose = np.concatenate([pose[:, -1, :3] + 0.1, unit(rng.normal(size=(b, 4)))], -1)
    arrays = dict(
        image_BxTxHxWx3=rng.uniform(size=(b, t, s, s, 3)),
        pose_BxTx7=pose,
        glyph_BxGxG=rng.uniform(size=(b, cfg.glyph_size, cfg.glyph_size)),
        time_BxT=np.sort(rng.uniform(size=(b, t)), axis=1),
        next_pose_Bx7=next_pose,
        next_image_BxHxWx3=rng.uniform(size=(b, s, s, 3)),
        next_pen_down_B=rng.integers(0, 2, size=b),
    )
    return Batch(**{k: jnp.asarray(v, jnp.float32) for k, v in arrays.items()})


# One jitted policy for the whole file: tests with the same config and mode share a compile.
APPLY = jax.jit(model.policy_apply, static_argnums=(1, 4))
ABLATIONS = [
    {"encoder": "resnet", "bidirectional": False, "variational": False},
    {"use_time": False, "blocks_per_stage": 2},
]


@pytest.fixture(scope="module")
def tiny():
    k_init, k_z = jax.random.split(jax.random.key(0))
    params = model.init_policy(k_init, TINY)
    batch = make_batch(0, TINY, b=2)
    return params, batch, k_z, APPLY(params, TINY, batch, k_z, True)


def test_policy_apply_values(tiny):
    _, batch, _, out = tiny
    assert out["next_pose_Bx7"].shape == (2, 7)
    assert out["next_image_BxHxWx3"].shape == (2, 16, 16, 3)
    assert out["mu_BxTxZ"].shape == (2, 3, 4)
    assert out["logstd_BxTxZ"].shape == (2, 3, 4)
    np.testing.assert_allclose(jnp.linalg.norm(out["next_pose_Bx7"][:, 3:], axis=-1), 1, atol=1e-5)
    image = np.asarray(out["next_image_BxHxWx3"])
    assert image.min() >= 0 and image.max() <= 1
    # The pose head starts small: the residual prediction starts near the last pose.
    step = out["next_pose_Bx7"][:, :3] - batch.pose_BxTx7[:, -1, :3]
    assert np.abs(step).max() < 0.5
    for leaf in jax.tree.leaves(out):
        assert np.all(np.isfinite(leaf))


@pytest.mark.parametrize("overrides", ABLATIONS)
@pytest.mark.parametrize("train", [False, True])
def test_ablation_shapes(overrides, train):
    # Abstract evaluation: traces every branch of the config without compiling it.
    cfg = dataclasses.replace(TINY, **overrides)
    params = jax.eval_shape(lambda k: model.init_policy(k, cfg), jax.random.key(0))
    batch = make_batch(0, cfg, b=5)
    out = jax.eval_shape(
        lambda p, b, k: model.policy_apply(p, cfg, b, k, train), params, batch, jax.random.key(1)
    )
    if not cfg.variational:  # No key needed, even in training mode.
        jax.eval_shape(lambda p, b: model.policy_apply(p, cfg, b, None, train), params, batch)
    shapes = {name: leaf.shape for name, leaf in out.items()}
    assert shapes == {
        "next_pose_Bx7": (5, 7),
        "next_image_BxHxWx3": (5, 16, 16, 3),
        "mu_BxTxZ": (5, 3, 4),
        "logstd_BxTxZ": (5, 3, 4),
        "pen_logit_B": (5,),
    }


def test_eval_is_deterministic_and_train_samples(tiny):
    params, batch, k1, train1 = tiny
    k2 = jax.random.key(7)
    eval1 = APPLY(params, TINY, batch, k1, False)
    eval2 = APPLY(params, TINY, batch, k2, False)
    np.testing.assert_array_equal(eval1["next_pose_Bx7"], eval2["next_pose_Bx7"])
    train2 = APPLY(params, TINY, batch, k2, True)
    assert not np.allclose(train1["next_pose_Bx7"], train2["next_pose_Bx7"])
    np.testing.assert_array_equal(train1["mu_BxTxZ"], eval1["mu_BxTxZ"])


def test_param_structure_follows_config():
    params = jax.eval_shape(lambda k: model.init_policy(k, TINY), jax.random.key(0))
    assert set(params) == {
        "image_encoder",
        "glyph_encoder",
        "encoder_head",
        "lstm",
        "latent_head",
        "pose_decoder",
        "image_decoder",
        "pen_decoder",
    }
    assert set(params["lstm"]) == {"fwd", "bwd"}
    assert "lateral" in params["image_encoder"]
    cfg = dataclasses.replace(TINY, bidirectional=False, encoder="resnet")
    ablation = jax.eval_shape(lambda k: model.init_policy(k, cfg), jax.random.key(0))
    assert set(ablation["lstm"]) == {"w_x", "w_h", "b"}
    assert "lateral" not in ablation["image_encoder"]
    assert nn.count_params(ablation) < nn.count_params(params)


@pytest.mark.parametrize("skip", [False, True])
def test_pose_skip_lets_the_decoder_see_the_last_pose(skip):
    cfg = dataclasses.replace(TINY, pose_skip=skip)
    params = model.init_policy(jax.random.key(0), cfg)
    assert params["pose_decoder"]["dense_0"]["w"].shape[0] == cfg.latent_dim + skip * (
        7 + cfg.glyph_dim
    )
    # Make the decoder's own output matter (init has tiny last-layer weights).
    last = f"dense_{len(params['pose_decoder']) - 1}"
    params["pose_decoder"][last]["w"] = params["pose_decoder"][last]["w"] * 300
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.normal(size=(4, cfg.latent_dim)), jnp.float32)
    pose = jnp.asarray(np.concatenate([rng.normal(size=(4, 3)), [[1.0, 0, 0, 0]] * 4], 1))
    shift = jnp.asarray([0.5, -0.2, 0.3, 0, 0, 0, 0], jnp.float32)
    glyph = jnp.asarray(rng.normal(size=(4, cfg.glyph_dim)), jnp.float32)
    moved = model.decode_pose(params, cfg, z, pose + shift, glyph) - model.decode_pose(
        params, cfg, z, pose, glyph
    )
    if skip:  # the residual is a function of the pose too: not a plain translation
        assert not np.allclose(moved[:, :3], shift[:3], atol=1e-3)
    else:  # through the residual alone, the output moves exactly with the last pose
        np.testing.assert_allclose(moved[:, :3], np.broadcast_to(shift[:3], (4, 3)), atol=1e-5)
        np.testing.assert_allclose(moved[:, 3:], 0, atol=1e-6)


def test_config_validation():
    with pytest.raises(ConfigError, match="encoder"):
        ModelConfig(encoder="vit")
    with pytest.raises(ConfigError, match="divisible"):
        ModelConfig(image_size=60)
    with pytest.raises(ConfigError, match="window"):
        ModelConfig(window=0)
    with pytest.raises(ConfigError, match="glimpse_ahead needs glimpse"):
        ModelConfig(glimpse=False)
    assert ModelConfig(channels=[8, 16]).channels == (8, 16)  # Lists become tuples.


def test_batch_shape_mismatch_is_a_config_error(tiny):
    params, batch, key, _ = tiny
    wrong = make_batch(1, dataclasses.replace(TINY, window=4))
    with pytest.raises(ConfigError, match="image_BxTxHxWx3"):
        APPLY(params, TINY, wrong, key, True)
    with pytest.raises(ConfigError, match="key"):
        APPLY(params, TINY, batch, None, True)


def test_canonicalize_pose():
    pose = jnp.array([[1.0, 2, 3, -0.5, 0.5, 0.5, 0.5], [1.0, 2, 3, 0.5, -0.5, 0.5, 0.5]])
    np.testing.assert_array_equal(
        geometry.canonicalize_pose(pose),
        [[1.0, 2, 3, 0.5, -0.5, -0.5, -0.5], [1.0, 2, 3, 0.5, -0.5, 0.5, 0.5]],
    )


def _window_batch(obs_seq, k, w):
    """The window of steps k-w+1 .. k of one observation sequence, padded with step 0."""
    idx = np.maximum(np.arange(k - w + 1, k + 1), 0)
    return Batch(
        image_BxTxHxWx3=obs_seq.image_HxWx3[None, idx],
        pose_BxTx7=obs_seq.pose_7[None, idx],
        glyph_BxGxG=obs_seq.glyph_GxG[None, 0],
        time_BxT=obs_seq.time[None, idx],
    )


def test_policy_step_equals_policy_apply_on_the_window():
    cfg = TINY
    params = model.init_policy(jax.random.key(0), cfg)
    steps, seeds = 5, 2
    seq = make_batch(3, dataclasses.replace(cfg, window=steps), b=seeds)
    # Observations per seed and step: obs_SxK (the glyph is the same at every step).
    obs = Observation(
        image_HxWx3=seq.image_BxTxHxWx3,
        pose_7=seq.pose_BxTx7,
        glyph_GxG=jnp.broadcast_to(seq.glyph_BxGxG[:, None], (seeds, steps, 8, 8)),
        time=seq.time_BxT,
    )

    def rollout(obs_K):
        def step(state, o):
            pose, _, state = model.policy_step(params, cfg, state, o)
            return state, pose

        return jax.lax.scan(step, model.init_window_state(cfg), obs_K)[1]

    poses_SxKx7 = jax.jit(jax.vmap(rollout))(obs)
    for s in range(seeds):
        obs_s = jax.tree.map(lambda a, s=s: a[s], obs)
        for k in range(steps):
            out = APPLY(params, cfg, _window_batch(obs_s, k, cfg.window), None, False)
            want = geometry.canonicalize_pose(out["next_pose_Bx7"][0])
            np.testing.assert_allclose(poses_SxKx7[s, k], want, atol=2e-5)
            assert poses_SxKx7[s, k, 3] >= 0


def _fit(cfg, batch, steps, lr):
    params = model.init_policy(jax.random.key(0), cfg)
    loss_cfg = loss.LossConfig(mse_image=0.1, kl=1e-4)
    opt = optax.adam(lr)

    @jax.jit
    def train_step(params, opt_state, key):
        (value, metrics), grads = jax.value_and_grad(loss.loss_fn, has_aux=True)(
            params, cfg, loss_cfg, batch, key
        )
        updates, opt_state = opt.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, metrics

    def pose_loss(metrics):
        return float(metrics["mse_t"] + metrics["mse_r"])

    opt_state = opt.init(params)
    key = jax.random.key(1)
    history = []
    for i in range(steps):
        params, opt_state, metrics = train_step(params, opt_state, jax.random.fold_in(key, i))
        history.append(pose_loss(metrics))
    return params, history


def test_loss_drops_10x_quickly():
    batch = make_batch(5, TINY, b=4)
    _, history = _fit(TINY, batch, 120, 1e-2)
    assert history[-1] < history[0] / 10, (history[0], history[-1])


@pytest.mark.slow
def test_overfits_one_batch():
    batch = make_batch(5, TINY, b=4)
    params, history = _fit(TINY, batch, 400, 1e-2)
    assert history[-1] < 1e-3, (history[0], history[-1])
    out = APPLY(params, TINY, batch, None, False)
    err = loss.pose_errors(out["next_pose_Bx7"], batch.next_pose_Bx7)
    assert float(err["mse_t"] + err["mse_r"]) < 1e-3
