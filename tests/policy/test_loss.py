"""The training loss of calligrax.policy.loss: hand-computed values, sign invariance, gradients."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL
from jax.test_util import check_grads

import calligrax  # noqa: F401  (sets the CPU XLA flags before jax starts)
from calligrax.errors import ConfigError
from calligrax.policy import loss, model
from calligrax.policy.inputs import Batch

TINY = TINY_MODEL
# The paper's terms only (pen = 0); the pen term has its own test.
LOSS = loss.LossConfig(mae_t=1.0, mse_t=2.0, mae_r=3.0, mse_r=4.0, mse_image=5.0, kl=0.5, pen=0.0)


def make_batch(seed, cfg, b=2, dtype=np.float32):
    rng = np.random.default_rng(seed)
    t, s = cfg.window, cfg.image_size

    def unit(q):
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    arrays = dict(
        image_BxTxHxWx3=rng.uniform(size=(b, t, s, s, 3)),
        pose_BxTx7=np.concatenate(
            [rng.normal(size=(b, t, 3)), unit(rng.normal(size=(b, t, 4)))], -1
        ),
        glyph_BxGxG=rng.uniform(size=(b, cfg.glyph_size, cfg.glyph_size)),
        time_BxT=np.sort(rng.uniform(size=(b, t)), axis=1),
        next_pose_Bx7=np.concatenate([rng.normal(size=(b, 3)), unit(rng.normal(size=(b, 4)))], -1),
        next_image_BxHxWx3=rng.uniform(size=(b, s, s, 3)),
        next_pen_down_B=rng.integers(0, 2, size=b),
    )
    return Batch(**{k: jnp.asarray(v, dtype) for k, v in arrays.items()})


APPLY = jax.jit(model.policy_apply, static_argnums=(1, 4))


@pytest.fixture(scope="module")
def setup():
    params = model.init_policy(jax.random.key(0), TINY)
    batch = make_batch(1, TINY)
    key = jax.random.key(2)
    out = APPLY(params, TINY, batch, key, True)
    return params, batch, key, out


def _kl_by_hand(mu, logstd):
    """Closed form per latent dim: 1/2 (sigma^2 + mu^2 - 1) - log sigma, summed over dims."""
    mu, logstd = np.asarray(mu, np.float64), np.asarray(logstd, np.float64)
    return np.sum(0.5 * (np.exp(2 * logstd) + mu**2 - 1) - logstd, axis=-1)


jit_loss = jax.jit(loss.loss_fn, static_argnums=(1, 2))


def test_gaussian_kl_hand_values():
    # N(1, 1) vs N(0, 1): 1/2 per dim. N(0, 2^2): 1/2 (4 - 1) - ln 2 = 1.5 - ln 2.
    np.testing.assert_allclose(loss.gaussian_kl(jnp.ones((2, 3)), jnp.zeros((2, 3))), [1.5, 1.5])
    np.testing.assert_allclose(
        loss.gaussian_kl(jnp.zeros((1,)), jnp.log(jnp.array([2.0]))), 1.5 - math.log(2), rtol=1e-6
    )
    assert float(loss.gaussian_kl(jnp.zeros((4,)), jnp.zeros((4,)))) == 0.0


def test_pose_errors_hand_values():
    pred = jnp.array([[0.0, 0, 0, 1, 0, 0, 0], [1.0, 1, 1, 0, 1, 0, 0]])
    # Sample 0: translation error (0.1, -0.2, 0.3); target quat -(1, 0, 0, 0) -> nearest +.
    # Sample 1: no translation error; target quat (0.6, -0.8, 0, 0): <p, q> = -0.8 < 0, so -q
    # is nearer; error p - (-q) = (0.6, 0.2, 0, 0).
    target = jnp.array([[-0.1, 0.2, -0.3, -1, 0, 0, 0], [1.0, 1, 1, 0.6, -0.8, 0, 0]])
    err = loss.pose_errors(pred, target)
    np.testing.assert_allclose(err["mae_t"], (0.1 + 0.2 + 0.3) / 6, rtol=1e-6)
    np.testing.assert_allclose(err["mse_t"], (0.01 + 0.04 + 0.09) / 6, rtol=1e-6)
    np.testing.assert_allclose(err["mae_r"], (0.6 + 0.2) / 8, rtol=1e-6)
    np.testing.assert_allclose(err["mse_r"], (0.36 + 0.04) / 8, rtol=1e-6)


def test_zero_prediction_error_leaves_only_kl(setup):
    params, batch, key, out = setup
    # Targets equal to the predictions made with the same key: every reconstruction term is 0.
    batch = dataclasses.replace(
        batch, next_pose_Bx7=out["next_pose_Bx7"], next_image_BxHxWx3=out["next_image_BxHxWx3"]
    )
    value, metrics = jit_loss(params, TINY, LOSS, batch, key)
    for name in ("mae_t", "mse_t", "mae_r", "mse_r", "mse_image"):
        assert float(metrics[name]) == pytest.approx(0.0, abs=1e-6), name
    kl = np.mean(_kl_by_hand(out["mu_BxTxZ"], out["logstd_BxTxZ"]))
    np.testing.assert_allclose(metrics["kl"], kl, rtol=1e-5)
    np.testing.assert_allclose(value, 0.5 * kl, rtol=1e-5)
    # The quaternion target flipped to -q gives the same loss.
    flipped = batch.next_pose_Bx7.at[:, 3:].multiply(-1.0)
    value_flipped, _ = jit_loss(
        params, TINY, LOSS, dataclasses.replace(batch, next_pose_Bx7=flipped), key
    )
    np.testing.assert_allclose(value_flipped, value, rtol=1e-6)


def test_pen_term_is_the_binary_cross_entropy_by_hand(setup):
    params, batch, key, out = setup
    logit = np.asarray(out["pen_logit_B"], np.float64)
    label = np.asarray(batch.next_pen_down_B, np.float64)
    # -y log s(l) - (1 - y) log(1 - s(l)), written in the overflow-free form.
    bce = np.maximum(logit, 0) - logit * label + np.log1p(np.exp(-np.abs(logit)))
    with_pen = dataclasses.replace(LOSS, pen=2.0)
    value, metrics = jit_loss(params, TINY, with_pen, batch, key)
    value0, _ = jit_loss(params, TINY, LOSS, batch, key)
    np.testing.assert_allclose(metrics["pen"], bce.mean(), rtol=1e-5)
    np.testing.assert_allclose(value - value0, 2.0 * bce.mean(), rtol=1e-4)
    with pytest.raises(ConfigError, match="next_pen_down_B"):
        loss.loss_fn(params, TINY, LOSS, dataclasses.replace(batch, next_pen_down_B=None), key)


def test_weighted_sum_golden(setup):
    params, batch, key, out = setup
    # Known errors: translation target off by +0.1 in x, image target off by 0.2 everywhere
    # (where that stays in [0, 1]... the MSE does not care), the target quaternion is -q.
    next_pose = out["next_pose_Bx7"].at[:, 0].add(0.1).at[:, 3:].multiply(-1.0)
    batch = dataclasses.replace(
        batch, next_pose_Bx7=next_pose, next_image_BxHxWx3=out["next_image_BxHxWx3"] + 0.2
    )
    value, metrics = jit_loss(params, TINY, LOSS, batch, key)
    kl = np.mean(_kl_by_hand(out["mu_BxTxZ"], out["logstd_BxTxZ"]))
    # MAE(t) = 0.1 / 3, MSE(t) = 0.01 / 3, rotation terms 0, MSE(I) = 0.04.
    want = 1.0 * 0.1 / 3 + 2.0 * 0.01 / 3 + 5.0 * 0.04 + 0.5 * kl
    np.testing.assert_allclose(metrics["mae_t"], 0.1 / 3, rtol=1e-4)
    np.testing.assert_allclose(metrics["mse_image"], 0.04, rtol=1e-4)
    np.testing.assert_allclose(value, want, rtol=1e-4)
    np.testing.assert_allclose(metrics["loss"], value)


def test_flipped_target_quaternion_same_loss_random(setup):
    params, batch, key, _ = setup
    value, _ = jit_loss(params, TINY, LOSS, batch, key)
    sign = jnp.array([[-1.0], [1.0]])  # Flip only the first sample's target.
    flipped = batch.next_pose_Bx7.at[:, 3:].multiply(sign)
    value_flipped, _ = jit_loss(
        params, TINY, LOSS, dataclasses.replace(batch, next_pose_Bx7=flipped), key
    )
    np.testing.assert_allclose(value_flipped, value, rtol=1e-6)


def test_not_variational_has_no_kl(setup):
    params, batch, key, _ = setup
    cfg = dataclasses.replace(TINY, variational=False)
    # The deterministic encoder head is the variational one without its log-std half.
    head = params["encoder_head"]["dense_1"]
    z = TINY.latent_dim
    params = {
        **params,
        "encoder_head": {
            **params["encoder_head"],
            "dense_1": {"w": head["w"][:, :z], "b": head["b"][:z]},
        },
    }
    value, metrics = jit_loss(params, cfg, LOSS, batch, key)
    assert float(metrics["kl"]) == 0.0
    weighted = sum(
        getattr(LOSS, n) * metrics[n] for n in ("mae_t", "mse_t", "mae_r", "mse_r", "mse_image")
    )
    np.testing.assert_allclose(value, weighted, rtol=1e-6)


@pytest.mark.slow
def test_loss_gradients_float64():
    with jax.enable_x64(True):
        # Jitter every parameter: with zero-initialized biases, a layer whose inputs are all
        # ReLU-dead puts the next ReLUs exactly at their kink, where finite differences and the
        # (one-sided) derivative disagree.
        rng = np.random.default_rng(5)
        params = jax.tree.map(
            lambda a: jnp.asarray(a, jnp.float64) + 0.05 * rng.normal(size=a.shape),
            model.init_policy(jax.random.key(0), TINY),
        )
        batch = make_batch(1, TINY, dtype=np.float64)
        key = jax.random.key(4)

        def f(params):
            return loss.loss_fn(params, TINY, LOSS, batch, key)[0]

        # MAE terms and ReLUs have kinks; a finite difference that straddles one is off by a
        # few 1e-4 relative, so the tolerance is 1e-3 (a wrong gradient is off by O(1)).
        check_grads(jax.jit(f), (params,), order=1, modes=("rev",), eps=1e-6, atol=1e-3, rtol=1e-3)


def test_config_validation_and_missing_targets(setup):
    params, batch, key, _ = setup
    with pytest.raises(ConfigError, match="kl"):
        loss.LossConfig(kl=-1.0)
    with pytest.raises(ConfigError, match="next_pose_Bx7"):
        loss.loss_fn(params, TINY, LOSS, dataclasses.replace(batch, next_pose_Bx7=None), key)
