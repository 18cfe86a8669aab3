"""Benchmark: scaling over devices, training samples/s and closed-loop control steps/s.

    python experiments/bench_devices.py --devices 1 2 4 8 [--per-device-batch 16]
        [--per-device-seeds 64] [--steps 50] [--rollout-steps 100] [--checkpoint RUN]
        [--config default] [--json out.json]

For each device count k it starts itself in a fresh process that sees only k devices (on a GPU
`CUDA_VISIBLE_DEVICES=0..k-1`; on the CPU `--xla_force_host_platform_device_count=k`, which
shows that the code runs, not how it scales). There it times, at a fixed per-device size:

- training: `train.step.TrainStep` over the mesh of the k devices, global batch
  k x `--per-device-batch`, on the config's demonstrations (generated when missing): two
  warm-up runs, then the median of `--repeats` runs of `--steps` steps;
- the closed loop: the policy (`--checkpoint`, else fresh weights of the config's model) writes
  一 for `--rollout-steps` control steps in `Engine.rollout` with k x `--per-device-seeds`
  perturbed seeds, sharded by seed; one warm-up, then the median of `--repeats` rollouts.

Scaling efficiency at k devices = rate(k) / (k x rate(1)). Writes a Markdown table to stdout
and, with `--json`, the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import jax
import numpy as np

import calligrax  # noqa: F401, I001  (XLA flags before jax)
from calligrax import devices
from calligrax.errors import CalligraxError
from calligrax.eval import agents, checkpoints
from calligrax.policy import model
from calligrax.policy.rules import PlannerRules
from calligrax.train import checkpoint
from calligrax.train.config import resolve_config
from calligrax.train.dataset import load_dataset
from calligrax.train.step import TrainStep, init_state
from calligrax.world import engine as world_engine
from calligrax.world import scene


def worker(args) -> dict:
    """Times training and the closed loop on every device this process sees."""
    mesh = devices.mesh()
    k = mesh.size
    cfg = resolve_config([args.config], [f"batch_size={k * args.per_device_batch}"])
    dataset = load_dataset(cfg, progress=False)
    step = TrainStep(cfg, dataset, mesh)
    state = step.place(init_state(jax.random.key(0), cfg))
    key = jax.random.key(1)

    def train_run():
        nonlocal state
        t0 = time.perf_counter()
        for _ in range(args.steps):
            state, metrics = step(state, key)
        jax.block_until_ready(metrics["loss"])
        return time.perf_counter() - t0

    for _ in range(2):
        train_run()
    train_s = statistics.median(train_run() for _ in range(args.repeats))

    if args.checkpoint:
        ckpt = checkpoint.load_checkpoint(args.checkpoint)
        params, model_cfg, norm = ckpt.policy_params, ckpt.config.model, ckpt.norm
    else:
        params, model_cfg, norm = model.init_policy(key, cfg.model), cfg.model, dataset.norm
    eng = world_engine.Engine(scene.load_model(), checkpoints.default_rollout())
    agent = agents.policy_agent(params, model_cfg, norm, eng.cfg.control_hz, "一", PlannerRules())
    seeds = k * args.per_device_seeds
    pert = eng.perturbations(np.arange(seeds), 1.0, 1.0)

    def rollout_run():
        state = agent.initial_state(["一"] * seeds)
        t0 = time.perf_counter()
        result = eng.rollout(agent.planner, state, pert, args.rollout_steps, progress=False)
        jax.block_until_ready(result.pose_BxTx7)
        return time.perf_counter() - t0

    rollout_run()
    rollout_s = statistics.median(rollout_run() for _ in range(args.repeats))
    return {
        "devices": k,
        "device_kind": jax.devices()[0].device_kind,
        "global_batch": cfg.batch_size,
        "train_samples_per_s": args.steps * cfg.batch_size / train_s,
        "seeds": seeds,
        "control_steps_per_s": seeds * args.rollout_steps / rollout_s,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--per-device-batch", type=int, default=16)
    parser.add_argument("--per-device-seeds", type=int, default=64)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--rollout-steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--checkpoint")
    parser.add_argument("--config", default="default")
    parser.add_argument("--json")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        try:
            print(json.dumps(worker(args)))
        except CalligraxError as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
        return 0

    rows = []
    gpu = jax.default_backend() == "gpu"
    for k in args.devices:
        env = dict(os.environ)
        if gpu:
            env["CUDA_VISIBLE_DEVICES"] = ",".join(map(str, range(k)))
        else:
            flags = env.get("XLA_FLAGS", "")
            env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={k}".strip()
        cmd = [sys.executable, __file__, "--worker", *sys.argv[1:]]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
        if done.returncode:
            print(f"error: {k} devices: {done.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            return 1
        rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
    base = rows[0]
    print(
        "| devices | global batch | train samples/s | efficiency | seeds | control steps/s | efficiency |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        s = r["devices"] / base["devices"]
        r["train_efficiency"] = r["train_samples_per_s"] / (s * base["train_samples_per_s"])
        r["rollout_efficiency"] = r["control_steps_per_s"] / (s * base["control_steps_per_s"])
        print(
            f"| {r['devices']} | {r['global_batch']} | {r['train_samples_per_s']:.0f} | "
            f"{r['train_efficiency']:.2f} | {r['seeds']} | {r['control_steps_per_s']:.0f} | "
            f"{r['rollout_efficiency']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
