"""Micro-benchmark: MJX on the CPU with and without XLA's fusion emitters.

Runs `mjx.kinematics` and a short `mjx.step` scan of the calligrax scene, vmapped over 64
seeds, in two fresh processes (the flag must be set before jax starts): one with calligrax's
default (`--xla_cpu_use_fusion_emitters=false`), one with the flag forced to `true`.
Reports compile time and the median of 5 timed calls after two warm-ups.

    python experiments/bench_cpu_flag.py [--batch 64] [--steps 20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, sys, time
import calligrax, jax, jax.numpy as jnp, numpy as np, mujoco
from mujoco import mjx
from calligrax import scene
batch, steps = int(sys.argv[1]), int(sys.argv[2])
m = mjx.put_model(scene.load_model())
d0 = mjx.make_data(m)
qpos = jnp.tile(jnp.append(jnp.asarray(scene.HOME_QPOS, jnp.float32), 0.0), (batch, 1))
ds = jax.vmap(lambda q: d0.replace(qpos=q))(qpos)
kin = jax.jit(jax.vmap(lambda d: mjx.kinematics(m, d)))
def roll(d):
    return jax.lax.scan(lambda d, _: (mjx.step(m, d), None), d, None, length=steps)[0]
step = jax.jit(jax.vmap(roll))
out = {}
for name, fn in (("kinematics", kin), ("step_scan", step)):
    t0 = time.perf_counter(); jax.block_until_ready(fn(ds)); compile_s = time.perf_counter() - t0
    jax.block_until_ready(fn(ds))
    times = []
    for _ in range(5):
        t0 = time.perf_counter(); jax.block_until_ready(fn(ds)); times.append(time.perf_counter() - t0)
    out[name] = dict(first_call_s=compile_s, median_ms=1e3 * float(np.median(times)))
print(json.dumps(out))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    results = {}
    for label, flags in (
        ("fast (default)", None),
        ("fusion emitters on", "--xla_cpu_use_fusion_emitters=true"),
    ):
        env = dict(os.environ)
        env.pop("XLA_FLAGS", None)
        if flags:
            env["XLA_FLAGS"] = flags
        cmd = [sys.executable, "-c", CHILD, str(args.batch), str(args.steps)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        results[label] = json.loads(proc.stdout.strip().splitlines()[-1])
    print(f"batch {args.batch}, {args.steps}-step scan; median of 5 after warm-up")
    print(f"{'setting':22s} {'kin ms':>9s} {'kin 1st s':>10s} {'scan ms':>9s} {'scan 1st s':>11s}")
    for label, r in results.items():
        k, s = r["kinematics"], r["step_scan"]
        print(
            f"{label:22s} {k['median_ms']:9.2f} {k['first_call_s']:10.1f} {s['median_ms']:9.1f} {s['first_call_s']:11.1f}"
        )
    fast, slow = results["fast (default)"], results["fusion emitters on"]
    print(
        f"speed-up: kinematics {slow['kinematics']['median_ms'] / fast['kinematics']['median_ms']:.0f}x, "
        f"step scan {slow['step_scan']['median_ms'] / fast['step_scan']['median_ms']:.0f}x"
    )


if __name__ == "__main__":
    main()
