"""Trains the tiny config on every device of every process (a subprocess of
tests/train/test_parallel.py, with XLA_FLAGS=--xla_force_host_platform_device_count=N or the
JAX_* variables of `calligrax.devices`): `DEMOS RUN STEPS`."""

from __future__ import annotations

import sys

from tiny_train import tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import devices
from calligrax.train import run as train_run

if __name__ == "__main__":
    devices.initialize()
    demos, run_dir, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
    cfg = tiny_config(demos, batch={"batch_size": 8}, steps={"steps": steps},
                      ckpt={"ckpt_every": steps}, ev={"eval_every": steps})  # fmt: skip
    train_run.run(cfg, run_dir, progress=False)
