"""The parameters' moving average: the recurrence by hand, and the policy a run saves."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from tiny_train import tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.train import checkpoint, optim
from calligrax.train import run as train_run


def test_param_average_follows_the_warmed_up_recurrence():
    decay = 0.5
    avg = optim.param_average(decay)
    params = jnp.asarray([1.0, -2.0])
    state = avg.init(params)
    mean = np.asarray(params)
    for n, step in enumerate([0.5, -1.0, 2.0, 0.25]):
        updates = jnp.full(2, step)
        out, state = jax.jit(avg.update)(updates, state, params)
        np.testing.assert_array_equal(out, updates)  # the updates pass unchanged
        params = params + updates
        d = min(decay, (1 + n) / (10 + n))  # 0.1, 0.18.., then the decay 0.5
        mean = d * mean + (1 - d) * np.asarray(params)
        np.testing.assert_allclose(state.mean_P, mean, rtol=1e-6)
    assert int(state.count) == 4


def test_policy_params_is_the_average_where_kept(demos_dir, dataset, tmp_path):
    cfg = tiny_config(demos_dir, a="optim.average_decay=0.9")
    result = train_run.run(cfg, tmp_path / "run", progress=False, dataset=dataset)
    ckpt = checkpoint.load_checkpoint(result.run_dir)
    assert isinstance(ckpt.opt_state[-1], optim.ParamAverage)
    average = optim.ParamLayout.of(ckpt.params).unflatten(ckpt.opt_state[-1].mean_P)
    for a, b, p in zip(
        jax.tree.leaves(ckpt.policy_params), jax.tree.leaves(average),
        jax.tree.leaves(ckpt.params), strict=True,
    ):  # fmt: skip
        np.testing.assert_array_equal(a, b)
    w, w_last = ckpt.policy_params["latent_head"]["w"], ckpt.params["latent_head"]["w"]
    assert not np.allclose(w, w_last)  # the average lags the last update
    plain = checkpoint.load_checkpoint(
        train_run.run(tiny_config(demos_dir, a="optim.average_decay=0"), tmp_path / "plain",
                      progress=False, dataset=dataset).run_dir
    )  # fmt: skip
    assert plain.policy_params is plain.params
