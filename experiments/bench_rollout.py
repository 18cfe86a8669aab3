"""Benchmark: closed-loop control steps per second of the batched engine, and where they go.

    python experiments/bench_rollout.py [--checkpoint RUN] [--seeds 64 1024 4096]
        [--ik graph mink] [--mink-seeds 1024] [--char 書] [--steps 101] [--json out.json]

For every seed count B and IK backend (`RolloutConfig.ik_backend`; mink only at `--mink-seeds`,
where its host path is affordable), the engine runs the policy of `--checkpoint` (default: the
scripted expert's replay) on B nominal seeds: one short rollout to compile, then `--repeats`
timed rollouts of `--steps` control steps (median). Closed-loop control steps per second =
B x (steps - 1) / seconds. Then each part of a control step on its own at the same B, as
jitted vmapped functions (median of 5 after two warm-ups): the planner (policy inference and
its rules), IK (in the graph; mink's host time is measured inside the rollout's callback),
physics (`substeps` MJX steps), ink, and the camera image (`render_full`: every geom, the
reference; `render_moving`: what the engine runs, the static scene traced once per episode).
`--no-components` skips those.

Every number comes from the same process and device; compare ratios within one output.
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
from calligrax.eval import agents
from calligrax.task import glyphs
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import ik, ink, render, scene, servo, static_image


def _median_ms(fn, *args, repeats: int = 5) -> float:
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _batch(tree, B):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (B, *jnp.shape(x))), tree)


def components(engine, agent, char, out, B) -> dict:
    """ms per control step of each part at batch B, from a mid-rollout state of `out`."""
    m, ids, cfg = engine.mjx_model, engine.ids, engine.cfg
    T = out.qpos_BxTx7.shape[1]
    qpos_8 = jnp.append(out.qpos_BxTx7[0, T // 2], out.compression_BxT[0, T // 2])
    d = mjx.forward(m, mjx.make_data(m).replace(qpos=qpos_8))
    d_B = _batch(d, B)
    q_B = jnp.asarray(out.qpos_BxTx7[:, T // 2])
    target_B = jnp.asarray(out.pose_BxTx7[:, T // 2 + 1])
    lag = jnp.asarray(servo.lag_seconds(engine.model), jnp.float32)
    canvas_B = jnp.asarray(out.canvas_BxHxW)
    lighting_B = _batch(engine.nominal_lighting, B)

    def physics(d, q):
        ctrl = servo.substep_ctrl(q, q + 1e-3, lag, cfg.substeps, 1 / cfg.control_hz, xp=jnp)
        return jax.lax.scan(lambda d, c: (mjx.step(m, d.replace(ctrl=c)), None), d, ctrl)[0]

    def image(d, c, li):
        return render.render(m, d, c, li, ids.camera, ids, cfg.render)

    def moving(d, c, li, static):
        return static_image.render_moving(m, d, c, li, static, ids.camera, ids, cfg.render)

    static_B = jax.jit(
        jax.vmap(lambda d, li: static_image.prepare_static(m, d, li, ids.camera, ids, cfg.render))
    )(d_B, lighting_B)
    obs_B = world_engine.Observation(
        image_HxWx3=jax.jit(jax.vmap(image))(d_B, canvas_B, lighting_B),
        pose_7=target_B,
        compression=jnp.full(B, 0.0015, jnp.float32),
        step=jnp.full(B, T // 2, jnp.int32),
    )
    state_B = agent.initial_state([char] * B)
    tips = jnp.tile(jnp.array([[0.0, 0.0, -0.001], [0.002, 0.001, -0.001]]), (B, 3, 1))
    home = jnp.asarray(scene.HOME_QPOS, jnp.float32)
    parts = {
        "planner": _median_ms(jax.jit(jax.vmap(agent.planner)), state_B, obs_B),
        "ik_graph": _median_ms(
            jax.jit(jax.vmap(lambda q, t: ik.graph_solve(m, ids.tip_site, q, t, cfg.ik, home))),
            q_B,
            target_B,
        ),
        "physics": _median_ms(jax.jit(jax.vmap(physics)), d_B, q_B),
        "ink": _median_ms(
            jax.jit(jax.vmap(lambda c, t: ink.deposit_path(c, t, cfg.ink))), canvas_B, tips
        ),
        "render_full": _median_ms(jax.jit(jax.vmap(image)), d_B, canvas_B, lighting_B),
        "render_moving": _median_ms(jax.jit(jax.vmap(moving)), d_B, canvas_B, lighting_B, static_B),
    }
    return {k: round(v, 2) for k, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="a run folder or ckpt_* (default: the expert)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[64])
    parser.add_argument("--ik", nargs="+", choices=ik.BACKENDS, default=list(ik.BACKENDS))
    parser.add_argument("--mink-seeds", type=int, nargs="*", default=[64, 1024])
    parser.add_argument("--char", default="書")
    parser.add_argument("--steps", type=int, default=101)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-components", action="store_true")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    model = scene.load_model()
    glyphs.load_glyph(args.char)  # an unknown character fails here, before any compile
    if args.checkpoint:
        ckpt = checkpoint.load_checkpoint(args.checkpoint)
        agent = agents.policy_agent(
            ckpt.policy_params, ckpt.config.model, ckpt.norm, 20.0, ckpt.config.data.characters
        )
        source = str(ckpt.path)
    else:
        agent = agents.expert_agent(model)
        source = "expert"
    rows = []
    for B in args.seeds:
        for backend in args.ik:
            if backend == "mink" and B not in args.mink_seeds:
                continue
            cfg = world_engine.RolloutConfig(record_images=False, ik_backend=backend)
            engine = world_engine.Engine(model, cfg)
            pert = engine.perturbations(np.zeros(B, np.int32), 0.0, 0.0)
            state = agent.initial_state([args.char] * B)
            t0 = time.perf_counter()
            engine.rollout(agent.planner, state, pert, cfg.chunk + 1)
            compile_s = time.perf_counter() - t0
            runs = [
                engine.rollout(agent.planner, state, pert, args.steps) for _ in range(args.repeats)
            ]
            seconds = statistics.median(r.seconds for r in runs)
            steps = args.steps - 1
            row = dict(
                seeds=B,
                ik=backend,
                control_steps=steps,
                compile_and_first_chunk_s=round(compile_s, 1),
                rollout_s=round(seconds, 3),
                ms_per_batch_step=round(1e3 * seconds / steps, 2),
                control_steps_per_s=round(B * steps / seconds, 1),
                ik_host_ms_per_step=round(1e3 * runs[0].ik_seconds / steps, 2),
            )
            if backend == "graph" and not args.no_components:
                row["component_ms_per_step"] = components(engine, agent, args.char, runs[0], B)
            print(json.dumps(row, ensure_ascii=False), flush=True)
            rows.append(row)
    speedups = {}
    for row in rows:
        mink = [r for r in rows if r["ik"] == "mink" and r["seeds"] == row["seeds"]]
        if row["ik"] == "graph" and mink:
            ratio = row["control_steps_per_s"] / mink[0]["control_steps_per_s"]
            speedups[str(row["seeds"])] = round(ratio, 2)
    result = dict(
        device=str(jax.devices()[0].device_kind),
        devices=len(jax.local_devices()),
        host=platform.processor() or platform.machine(),
        agent=source,
        char=args.char,
        rows=rows,
        graph_over_mink=speedups,
    )
    print(json.dumps(result, ensure_ascii=False, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, ensure_ascii=False, indent=1)


if __name__ == "__main__":
    main()
