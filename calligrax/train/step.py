"""One jitted, state-donating training step, and its NaN/Inf guard."""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from calligrax import devices
from calligrax.errors import CalligraxError
from calligrax.policy import augment, loss, model
from calligrax.train.config import TrainConfig
from calligrax.train.dataset import Dataset, DeviceData, gather_batch, with_pen_inputs
from calligrax.train.optim import ParamLayout, lr_schedule, make_optimizer

LOSS_TERMS = ("mae_t", "mse_t", "mae_r", "mse_r", "mse_image", "kl", "pen")


class TrainingDivergedError(CalligraxError):
    """A loss term or the gradient became NaN or infinite."""


# --------------------------------------------------------------------------------------------
# The step.


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TrainState:
    """What a step updates (and donates).

    Attributes:
      params: policy parameters (the `model.init_policy` pytree).
      opt_state: optax state over the flat parameter vector (see `ParamLayout`).
      step: int32 scalar, updates done.
    """

    params: Any
    opt_state: Any
    step: jax.Array


def init_state(key: jax.Array, cfg: TrainConfig) -> TrainState:
    """Fresh parameters and optimizer state at step 0."""
    params = model.init_policy(key, cfg.model)
    layout = ParamLayout.of(params)
    opt_state = make_optimizer(cfg.optim, cfg.steps, layout).init(layout.flatten(params))
    return TrainState(params, opt_state, jnp.zeros((), jnp.int32))


# Traces of the step function by its static config: a Python side effect runs only while jax
# traces, so the count stays 1 however many steps run (the test of "compiles once").
_TRACES: collections.Counter = collections.Counter()


def _split(tree: Any, by_sample: jax.sharding.NamedSharding | None) -> Any:
    """`tree` (leading axis: samples) constrained to be split over the devices (None: as is)."""
    return tree if by_sample is None else jax.lax.with_sharding_constraint(tree, by_sample)


@functools.partial(jax.jit, static_argnames=("step_cfg", "by_sample"), donate_argnums=0)
def _train_step(
    state: TrainState,
    key: jax.Array,
    data: DeviceData,
    train_idx_M: jax.Array,
    *,
    step_cfg: tuple,
    by_sample: jax.sharding.NamedSharding | None = None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    _TRACES[step_cfg, by_sample] += 1
    model_cfg, loss_cfg, augment_cfg, optim_cfg, steps, batch_size = step_cfg
    k_batch, k_augment, k_latent = jax.random.split(jax.random.fold_in(key, state.step), 3)
    t_B = train_idx_M[jax.random.randint(k_batch, (batch_size,), 0, train_idx_M.shape[0])]
    t_B = _split(t_B, by_sample)  # each device gathers, augments and differentiates its share
    batch = gather_batch(data, t_B, model_cfg.window, model_cfg.glimpse_ahead)
    batch = _split(augment.augment(k_augment, augment_cfg, batch), by_sample)
    batch = with_pen_inputs(data, batch, t_B, model_cfg.glimpse_ahead)
    grad_fn = jax.value_and_grad(loss.loss_fn, has_aux=True)
    (_, metrics), grads = grad_fn(state.params, model_cfg, loss_cfg, batch, k_latent)
    layout = ParamLayout.of(state.params)
    flat_params, flat_grads = layout.flatten(state.params), layout.flatten(grads)
    optimizer = make_optimizer(optim_cfg, steps, layout)
    updates, opt_state = optimizer.update(flat_grads, state.opt_state, flat_params)
    params = layout.unflatten(flat_params + updates)
    metrics = {
        **metrics,
        "grad_norm": jnp.linalg.norm(flat_grads),
        "lr": lr_schedule(optim_cfg, steps)(state.step),
    }
    return TrainState(params, opt_state, state.step + 1), metrics


class TrainStep:
    """`train_step(state, key) -> (state, metrics)`: one jitted, state-donating update.

    Inside the one jit: per-step key `fold_in(key, state.step)` split into batch, augmentation
    and latent-sample keys; uniform sampling of training windows; the device gather;
    `augment.augment`; `loss.loss_fn` and its gradient; the optax update. The jitted function
    is module level with the config static, so runs of one config in one process (a resume,
    the tests) share its compilation.

    Over several devices (`calligrax.devices.training_mesh`) the same global batch is drawn; its
    samples are split over the devices, the data, parameters and optimizer state replicated
    (`place`), and XLA sums the gradient over the devices (docs/decisions.md#many-devices).
    """

    def __init__(self, cfg: TrainConfig, dataset: Dataset, mesh: jax.sharding.Mesh | None = None):
        self.cfg = cfg
        self.step_cfg = (cfg.model, cfg.loss, cfg.augment, cfg.optim, cfg.steps, cfg.batch_size)
        self.mesh = mesh or devices.training_mesh(cfg.batch_size)
        self.per_device_batch = devices.split(cfg.batch_size, "batch_size", self.mesh)
        self._by_sample = devices.batch_sharding(self.mesh)
        self._data = devices.replicate(dataset.device, self.mesh)
        self._train_idx = devices.replicate(dataset.train_idx_M, self.mesh)

    @property
    def trace_count(self) -> int:
        """How often the step of this config has been traced in this process."""
        return _TRACES[self.step_cfg, self._by_sample]

    def place(self, state: TrainState) -> TrainState:
        """The state replicated over the mesh (as it is on one device)."""
        return devices.replicate(state, self.mesh)

    def __call__(self, state: TrainState, key: jax.Array) -> tuple[TrainState, dict]:
        return _train_step(
            state, key, self._data, self._train_idx, step_cfg=self.step_cfg,
            by_sample=self._by_sample,
        )  # fmt: skip


def check_finite(step: int, metrics: dict[str, float], lr: float) -> None:
    """Raises `TrainingDivergedError` naming the step and the non-finite terms."""
    bad = [f"{k}={v}" for k, v in metrics.items() if not math.isfinite(v)]
    if bad:
        raise TrainingDivergedError(
            f"training diverged at step {step}: {', '.join(bad)} (non-finite); nothing of this "
            f"state was saved; lower optim.lr (now {lr:g}) or optim.grad_clip, or resume from "
            "the last checkpoint"
        )
