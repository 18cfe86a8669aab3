"""Benchmark: batched expert rollouts of one character, and where the time goes.

    python experiments/bench_rollout.py --seeds 64 --char 書 [--steps N] [--json out.json]

Runs the scripted expert through `calligrax.world.engine.Engine` for B seeds (nominal condition),
once to compile and once timed, then times each part of a control step on its own at the
same batch size, as jitted vmapped functions (median of 5 after two warm-ups):

- physics: `substeps` MJX steps of the arm with the servo setpoints;
- render: the ray-cast camera image of every seed;
- ink: the brush update from the substep tip positions;
- IK: mink on the host for every seed (measured inside the rollout's callback).

`--steps` limits the rollout to the first N control steps (large batches on a GPU, where the
host-side IK bounds the step rate); the default is the whole character.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

import calligrax  # noqa: F401  (CPU XLA flag before jax starts)
from calligrax.task import expert, glyphs
from calligrax.world import cell, ink, render, scene, servo
from calligrax.world import engine as world_engine


def _median_ms(fn, *args, repeats: int = 5) -> float:
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--char", default="書")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    B = args.seeds

    model = scene.load_model()
    plan = expert.plan(
        glyphs.load_glyph(args.char),
        start_tip_3=cell.home_tip(model),
        paper_z=cell.paper_z(model),
    )
    T = min(plan.num_steps, args.steps or plan.num_steps)
    engine = world_engine.Engine(model, world_engine.RolloutConfig(record_images=False))
    cfg = engine.cfg
    pert = engine.perturbations(np.zeros(B, np.int32), 0.0, 0.0)
    state = {"plan_Tx7": jnp.asarray(np.repeat(plan.pose_Tx7[None].astype(np.float32), B, 0))}
    t0 = time.perf_counter()
    engine.rollout(world_engine.expert_planner, state, pert, min(T, cfg.chunk + 1))
    compile_s = time.perf_counter() - t0
    out = engine.rollout(world_engine.expert_planner, state, pert, T)
    steps = T - 1
    step_ms = 1e3 * out.seconds / steps

    # Components at the same batch size, from a mid-rollout state.
    m = engine.mjx_model
    ids = engine.ids
    d = mjx.forward(m, mjx.make_data(m).replace(qpos=jnp.asarray(out.qpos_BxTx7[0, T // 2])))
    d_B = jax.tree.map(lambda x: jnp.broadcast_to(x, (B, *x.shape)), d)
    q_B = jnp.asarray(out.qpos_BxTx7[:, T // 2])
    lag = jnp.asarray(servo.lag_seconds(model), jnp.float32)

    def physics(d, q):
        ctrl = servo.substep_ctrl(q, q + 1e-3, lag, cfg.substeps, 1 / cfg.control_hz, xp=jnp)
        return jax.lax.scan(lambda d, c: (mjx.step(m, d.replace(ctrl=c)), None), d, ctrl)[0]

    canvas_B = jnp.asarray(np.repeat(out.canvas_BxHxW[:1], B, 0))
    lighting = jax.tree.map(lambda x: jnp.broadcast_to(x, (B, *x.shape)), engine.nominal_lighting)
    tips = jnp.tile(jnp.array([[0.0, 0.0, -0.001], [0.002, 0.001, -0.001]]), (B, 3, 1))
    parts = {
        "physics": _median_ms(jax.jit(jax.vmap(physics)), d_B, q_B),
        "render": _median_ms(
            jax.jit(
                jax.vmap(lambda d, c, li: render.render(m, d, c, li, ids.camera, ids, cfg.render))
            ),
            d_B,
            canvas_B,
            lighting,
        ),
        "ink": _median_ms(
            jax.jit(jax.vmap(lambda c, t: ink.deposit_path(c, t, cfg.ink))), canvas_B, tips
        ),
        "ik": 1e3 * out.ik_seconds / steps,
    }
    result = dict(
        device=str(jax.devices()[0].device_kind),
        host=platform.processor() or platform.machine(),
        char=args.char,
        seeds=B,
        control_steps=steps,
        compile_and_first_chunk_s=round(compile_s, 1),
        rollout_s=round(out.seconds, 2),
        ms_per_control_step=round(step_ms, 2),
        control_steps_per_s=round(steps / out.seconds, 1),
        seed_steps_per_s=round(B * steps / out.seconds, 1),
        component_ms_per_step={k: round(v, 2) for k, v in parts.items()},
    )
    print(json.dumps(result, ensure_ascii=False, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, ensure_ascii=False, indent=1)


if __name__ == "__main__":
    main()
