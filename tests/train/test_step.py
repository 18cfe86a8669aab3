"""The jitted train step: one compile, donation, the NaN guard."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiny_train import tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.train import checkpoint
from calligrax.train import run as train_run
from calligrax.train import step as train_step

# --------------------------------------------------------------------------------------- step


def test_train_step_compiles_once_and_donates(demos_dir, dataset):
    cfg = tiny_config(demos_dir)
    step = train_step.TrainStep(cfg, dataset)
    state = train_step.init_state(jax.random.key(0), cfg)
    key = jax.random.key(1)
    before = step.trace_count  # other tests of this process may have compiled it already
    losses = []
    for i in range(5):
        old = state
        state, metrics = step(state, key)
        losses.append(float(metrics["loss"]))
        if i == 0:
            first = step.trace_count
    assert first - before <= 1 and first >= 1
    assert step.trace_count == first  # four more steps, no new trace
    assert int(state.step) == 5
    assert old.params["latent_head"]["w"].is_deleted()  # donated
    assert np.all(np.isfinite(losses)) and len(set(losses)) == 5  # a fresh batch every step


def test_nan_guard_stops_with_the_step_and_term(demos_dir, dataset, tmp_path):
    poisoned = dataclasses.replace(
        dataset,
        device=dataclasses.replace(
            dataset.device, pose_Nx7=dataset.device.pose_Nx7.at[:, 0].set(jnp.nan)
        ),
    )
    with pytest.raises(train_step.TrainingDivergedError, match=r"at step 1: loss=nan.*mae_t=nan"):
        train_run.run(tiny_config(demos_dir), tmp_path / "r", progress=False, dataset=poisoned)
    assert not checkpoint.list_checkpoints(tmp_path / "r")
