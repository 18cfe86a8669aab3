"""Benchmark: one control step's camera images for B seeds, `render` against `render_moving`.

    python experiments/bench_render.py [--seeds 64] [--repeats 5] [--scale 1.0]

Both jitted and vmapped over seeds as in the engine, with its `RenderConfig(shadows=False)`, on
two sets of arm poses: `home` (the arm near home, out of view) and `writing` (the pen tip
anywhere over the sheet, up to 2 cm above it). The seeds are perturbed at `--scale` (lighting
and pose); canvases are random. Prints the median of `--repeats` runs after two warm-ups, the
two renderers timed in turn, and the once-per-episode `prepare_static`.
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

import calligrax  # noqa: F401  (CPU XLA flag before jax starts)
from calligrax.world import perturb, render, scene, static_image


def _pen_down_qpos(model: mujoco.MjModel, ids, targets_Bx3: np.ndarray) -> np.ndarray:
    """Joints putting the pen tip at each target (damped least squares from home, C MuJoCo)."""
    data = mujoco.MjData(model)
    jac = np.zeros((3, model.nv))
    qpos = []
    for target_3 in targets_Bx3:
        data.qpos[:7], data.qpos[7] = scene.HOME_QPOS, 0.0
        for _ in range(100):
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            err = target_3 - data.site_xpos[ids.tip_site]
            mujoco.mj_jacSite(model, data, jac, None, ids.tip_site)
            data.qpos[:] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(3), err)
        qpos.append(data.qpos[:7].copy())
    return np.asarray(qpos, np.float32)


def _medians_ms(fns: dict, repeats: int) -> dict:
    """Median wall time [ms] of each zero-argument function, run in turn after two warm-ups."""
    for fn in fns.values():
        jax.block_until_ready(fn())
        jax.block_until_ready(fn())
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scale", type=float, default=1.0, help="lighting and pose scale")
    args = parser.parse_args()
    B = args.seeds

    model = scene.load_model()
    ids = scene.scene_ids(model)
    mjx_model = mjx.put_model(model)
    cfg = render.RenderConfig(shadows=False)
    rng = np.random.default_rng(0)
    perts = perturb.sample_batch(
        jnp.arange(B), args.scale, args.scale, render.nominal_lighting(model)
    )
    axes = perturb.model_axes(mjx_model)
    models = perturb.apply_to_batch(mjx_model, perts, ids)
    key_mask, key_ink = jax.random.split(jax.random.key(0))
    canvas_BxHxW = jnp.where(
        jax.random.uniform(key_mask, (B, 300, 300)) > 0.7,
        jax.random.uniform(key_ink, (B, 300, 300)),
        0.0,
    )
    targets_Bx3 = (
        scene.PAPER_CENTER + np.c_[rng.uniform(-0.05, 0.05, (B, 2)), rng.uniform(0.0, 0.02, B)]
    )
    poses = {
        "home": np.asarray(perturb.initial_qpos(jnp.asarray(scene.HOME_QPOS), perts)),
        "writing": _pen_down_qpos(model, ids, targets_Bx3),
    }

    data0 = mjx.make_data(mjx_model)
    kinematics = jax.jit(
        jax.vmap(
            lambda m, q: render.kinematics(m, data0.replace(qpos=jnp.append(q, 0.0))),
            in_axes=(axes, 0),
        )
    )
    full = jax.jit(
        jax.vmap(
            lambda m, d, c, light: render.render(m, d, c, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0, 0),
        )
    )
    prepare = jax.jit(
        jax.vmap(
            lambda m, d, light: static_image.prepare_static(m, d, light, ids.camera, ids, cfg),
            in_axes=(axes, 0, 0),
        )
    )
    moving = jax.jit(
        jax.vmap(
            lambda m, d, c, light, s: static_image.render_moving(
                m, d, c, light, s, ids.camera, ids, cfg
            ),
            in_axes=(axes, 0, 0, 0, 0),
        )
    )

    print(f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), B = {B} seeds")
    print(f"{'poses':8} {'render ms':>10} {'render_moving ms':>17} {'ratio':>6} {'prepare ms':>11}")
    for name, qpos_Bx7 in poses.items():
        datas = kinematics(models, jnp.asarray(qpos_Bx7, jnp.float32))
        statics = prepare(models, datas, perts.lighting)
        ms = _medians_ms(
            {
                "render": lambda: full(models, datas, canvas_BxHxW, perts.lighting),
                "moving": lambda: moving(models, datas, canvas_BxHxW, perts.lighting, statics),
                "prepare": lambda: prepare(models, datas, perts.lighting),
            },
            args.repeats,
        )
        ratio = ms["render"] / ms["moving"]
        print(
            f"{name:8} {ms['render']:10.1f} {ms['moving']:17.1f} {ratio:6.2f} {ms['prepare']:11.1f}"
        )


if __name__ == "__main__":
    main()
