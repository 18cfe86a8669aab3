"""AdamW over the flat parameter vector (docs/decisions.md#param-layout)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from calligrax.train.config import OptimConfig


@dataclass(frozen=True, eq=False)
class ParamLayout:
    """The parameter pytree as one flat vector: weight matrices and kernels first, then the rest.

    The optimizer works on that vector, not leaf by leaf: XLA:CPU (jax 0.10) compiles an optax
    update over the 64 leaves of even the tiny test model about 6x slower than over one vector
    (7.9 s against 1.3 s, measured), which dominated the compile of a step. Leaves with
    ndim >= 2 come first, so the weight-decay mask is just `index < decayed`.

    Attributes:
      treedef: the pytree structure.
      shapes: every leaf's shape, in tree order.
      order: tree-order leaf indices in vector order.
      decayed: number of vector entries (a prefix) under weight decay.
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    order: tuple[int, ...]
    decayed: int

    @classmethod
    def of(cls, params: Any) -> ParamLayout:
        """The layout of a parameter pytree (arrays or `jax.ShapeDtypeStruct`s)."""
        leaves, treedef = jax.tree.flatten(params)
        shapes = tuple(tuple(x.shape) for x in leaves)
        order = tuple(sorted(range(len(leaves)), key=lambda i: len(shapes[i]) < 2))
        decayed = sum(math.prod(shapes[i]) for i in order if len(shapes[i]) >= 2)
        return cls(treedef, shapes, order, decayed)

    @property
    def size(self) -> int:
        """Length of the flat vector."""
        return sum(math.prod(s) for s in self.shapes)

    def flatten(self, params: Any) -> jax.Array:
        """Pytree -> flat_P."""
        leaves = jax.tree.leaves(params)
        return jnp.concatenate([jnp.ravel(leaves[i]) for i in self.order])

    def unflatten(self, flat_P: jax.Array) -> Any:
        """flat_P -> pytree."""
        sizes = [math.prod(self.shapes[i]) for i in self.order]
        parts = jnp.split(flat_P, np.cumsum(sizes)[:-1])
        leaves = [None] * len(self.shapes)
        for i, part in zip(self.order, parts, strict=True):
            leaves[i] = part.reshape(self.shapes[i])
        return jax.tree.unflatten(self.treedef, leaves)


def lr_schedule(optim: OptimConfig, total_steps: int) -> optax.Schedule:
    """Linear warmup to `optim.lr`, then cosine decay to `lr * final_lr_fraction` at the end."""
    warmup = min(optim.warmup_steps, max(total_steps - 1, 0))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=optim.lr,
        warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1),
        end_value=optim.lr * optim.final_lr_fraction,
    )


def _decay_prefix(weight_decay: float, decayed: int) -> optax.GradientTransformation:
    """AdamW's decoupled weight decay on the first `decayed` entries of a flat vector."""

    def init(params):
        del params
        return optax.EmptyState()

    def update(updates, state, params):
        mask = jnp.arange(updates.shape[0]) < decayed
        return updates + jnp.where(mask, weight_decay * params, 0.0), state

    return optax.GradientTransformation(init, update)


class ParamAverage(NamedTuple):
    """`param_average`'s state: the running average of the updated parameters.

    Attributes:
      mean_P: the average, flat (P,).
      count: int32 scalar, updates averaged.
    """

    mean_P: jax.Array
    count: jax.Array


def param_average(decay: float) -> optax.GradientTransformation:
    """An exponential moving average of the parameters after each update, kept in the state
    (the updates pass unchanged); the decay warms up as min(decay, (1 + n) / (10 + n)) so the
    average forgets the initialization (docs/decisions.md#param-average). optax averages
    updates (`optax.ema`), not parameters, hence our own."""

    def init(params):
        return ParamAverage(jnp.asarray(params), jnp.zeros((), jnp.int32))

    def update(updates, state, params):
        n = state.count.astype(jnp.float32)
        d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
        mean_P = d * state.mean_P + (1.0 - d) * (params + updates)
        return updates, ParamAverage(mean_P, state.count + 1)

    return optax.GradientTransformation(init, update)


def make_optimizer(
    optim: OptimConfig, total_steps: int, layout: ParamLayout
) -> optax.GradientTransformation:
    """AdamW on the flat parameter vector of `layout`: global-norm clipping, Adam, weight decay
    of the weights and kernels (not biases and norm parameters), the learning-rate schedule
    (the same chain as `optax.adamw` with a mask); with `optim.average_decay`, last, the
    parameters' moving average (`param_average`)."""
    chain = [
        optax.clip_by_global_norm(optim.grad_clip),
        optax.scale_by_adam(b1=optim.b1, b2=optim.b2),
        _decay_prefix(optim.weight_decay, layout.decayed),
        optax.scale_by_learning_rate(lr_schedule(optim, total_steps)),
    ]
    if optim.average_decay:
        chain.append(param_average(optim.average_decay))
    return optax.chain(*chain)


def policy_params(params: Any, opt_state: Any) -> Any:
    """The parameters the policy acts with: the moving average where the optimizer keeps one
    (`param_average`), else `params` itself."""
    if isinstance(opt_state, tuple) and opt_state and isinstance(opt_state[-1], ParamAverage):
        return ParamLayout.of(params).unflatten(opt_state[-1].mean_P)
    return params
