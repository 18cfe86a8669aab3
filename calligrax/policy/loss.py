"""The training objective, the paper's eq. 2-3.

    L = l1 MAE(t) + l2 MSE(t) + l3 MAE(R) + l4 MSE(R) + l5 MSE(I) + l6 KL

t: the next pen-tip translation (3, normalized units); R: the next pen orientation as a unit
quaternion (4); I: the next camera image (HxWx3 in [0, 1]); KL: the KL divergence of the
encoder's diagonal Gaussian q(z|s) from the prior N(0, I). The paper replaces the negative
log-likelihood reconstruction term of the VAE bound by the MAE + MSE mix (after Zhang et al.,
2018) and weights the KL by l6. calligrax adds `pen` x BCE(pen-down logit) for models with a
pen head (`ModelConfig.pen_head`, not in the paper).

Quaternion sign: q and -q are the same rotation, and the demonstrations' quaternions carry
an arbitrary sign convention (w >= 0), which jumps when w crosses 0. Per sample, the target
is whichever of q and -q is nearer to the prediction (the smaller squared error, i.e. the
sign of <q_pred, q>); both rotation terms use that one target.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import optax

from calligrax import geometry
from calligrax.errors import ConfigError
from calligrax.policy import model, nn
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Batch


@dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms (the paper's lambda_1 .. lambda_6).

    Attributes:
      mae_t: lambda_1, mean absolute error of the translation.
      mse_t: lambda_2, mean squared error of the translation.
      mae_r: lambda_3, mean absolute error of the quaternion.
      mse_r: lambda_4, mean squared error of the quaternion.
      mse_image: lambda_5, mean squared error of the predicted image.
      kl: lambda_6, weight of the KL term (ignored when the model is not variational).
      pen: weight of the pen-down binary cross-entropy (models with `pen_head`; not in the
        paper, see `ModelConfig.pen_head`).
    """

    mae_t: float = 1.0
    mse_t: float = 1.0
    mae_r: float = 1.0
    mse_r: float = 1.0
    mse_image: float = 1.0
    kl: float = 1e-3
    pen: float = 0.1

    def __post_init__(self):
        for name in ("mae_t", "mse_t", "mae_r", "mse_r", "mse_image", "kl", "pen"):
            value = getattr(self, name)
            if not value >= 0:
                raise ConfigError(f"LossConfig.{name}={value}: weights must be >= 0")


def gaussian_kl(mu: jax.Array, logstd: jax.Array) -> jax.Array:
    """KL(N(mu, diag(sigma^2)) || N(0, I)) summed over the last (latent) axis.

        KL = -1/2 sum_j (1 + log sigma_j^2 - mu_j^2 - sigma_j^2),  sigma = exp(logstd)

    (the negative of the paper's eq. 2 first term; jax examples/mnist_vae.py `gaussian_kl`).

    Returns:
      The KL per distribution, shape mu.shape[:-1], in nats.
    """
    return -0.5 * jnp.sum(1.0 + 2.0 * logstd - mu**2 - jnp.exp(2.0 * logstd), axis=-1)


def pose_errors(pred_Bx7: jax.Array, target_Bx7: jax.Array) -> dict[str, jax.Array]:
    """The four pose terms (means over the batch and the components), sign-invariant in q."""
    err_t = pred_Bx7[:, :3] - target_Bx7[:, :3]
    q_pred = pred_Bx7[:, 3:]
    err_r = q_pred - geometry.nearest_quaternion(q_pred, target_Bx7[:, 3:])
    return {
        "mae_t": jnp.mean(jnp.abs(err_t)),
        "mse_t": jnp.mean(err_t**2),
        "mae_r": jnp.mean(jnp.abs(err_r)),
        "mse_r": jnp.mean(err_r**2),
    }


def pen_bce(logit_B: jax.Array, label_B: jax.Array) -> jax.Array:
    """Binary cross-entropy of logits against {0, 1} labels, stable for any logit (optax's)."""
    return optax.sigmoid_binary_cross_entropy(logit_B, label_B)


def loss_fn(
    params: nn.Params,
    cfg: ModelConfig,
    loss_cfg: LossConfig,
    batch: Batch,
    key: jax.Array,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The weighted training loss on one batch (the policy in training mode).

    Args:
      params: policy parameters.
      cfg: the model config.
      loss_cfg: the weights.
      batch: inputs and targets (next_pose_Bx7, next_image_BxHxWx3 must be set).
      key: PRNG key of the reparameterized latent sample.

    Returns:
      (loss, metrics): the scalar loss and the unweighted terms "mae_t", "mse_t", "mae_r",
      "mse_r", "mse_image", "kl" (mean over batch and window steps of the per-step KL summed
      over latent dims; 0 when not variational), "pen" (mean binary cross-entropy of the
      pen-down logit; 0 without `cfg.pen_head`) and "loss".
    """
    if batch.next_pose_Bx7 is None or batch.next_image_BxHxWx3 is None:
        raise ConfigError("loss_fn needs a Batch with next_pose_Bx7 and next_image_BxHxWx3 set")
    if cfg.pen_head and batch.next_pen_down_B is None:
        raise ConfigError("loss_fn of a pen_head model needs a Batch with next_pen_down_B set")
    out = model.policy_apply(params, cfg, batch, key, train=True)
    terms = pose_errors(out["next_pose_Bx7"], batch.next_pose_Bx7)
    terms["mse_image"] = jnp.mean((out["next_image_BxHxWx3"] - batch.next_image_BxHxWx3) ** 2)
    if cfg.variational:
        terms["kl"] = jnp.mean(gaussian_kl(out["mu_BxTxZ"], out["logstd_BxTxZ"]))
    else:
        terms["kl"] = jnp.zeros((), terms["mse_t"].dtype)
    if cfg.pen_head:
        terms["pen"] = jnp.mean(pen_bce(out["pen_logit_B"], batch.next_pen_down_B))
    else:
        terms["pen"] = jnp.zeros((), terms["mse_t"].dtype)
    loss = sum(getattr(loss_cfg, name) * value for name, value in terms.items())
    return loss, {**terms, "loss": loss}
