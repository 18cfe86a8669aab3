"""Benchmark: training throughput of the policy (samples/s, FLOPs, fraction of peak).

    python experiments/bench_train.py --batch-sizes 32 64 --configs default full \\
        [--peak-tflops X] [--json out.json]

The timed unit is one jitted, donated train step, the same work as a real one:
uint8 window -> [0, 1] floats, `augment.augment` (pose noise, image shift, colour jitter),
`jax.value_and_grad(loss.loss_fn)` (the policy in training mode, every loss term) and an
optax Adam update. Data are synthetic and stay on the device (random uint8 images of the
model's image size, random poses, glyphs and times), so this measures the step, not the
input pipeline. Per (config, batch): two warm-up runs of `--steps` steps, then the median
of `--repeats` timed runs.

FLOPs per sample are XLA's own count for the compiled step
(`jit(...).lower(...).compile().cost_analysis()["flops"]`) divided by the batch size
("xla" in the JSON). XLA's cost analysis counts a while loop's body once, not once per trip
(checked: a `lax.scan` of 8 matmuls counts as 1), so the (Bi)LSTM's scans over the window,
forward and backward, are undercounted. The correction is measured, not assumed: the
LSTM + latent head's value-and-grad is compiled alone at window 1 (XLA inlines a one-trip
loop) and at window W, and the missing (W * cost(1) - cost(W) - (W - 1) * cost(head)) is
added. Achieved FLOP/s use the corrected count.

Peak: `--peak-tflops`, else a default for the device. The model runs in float32, and on an
H100/H200 XLA's default matmul and convolution precision for float32 inputs is TF32 on the
tensor cores (`jax.default_matmul_precision` unset = DEFAULT = TF32 on Ampere and later),
so the honest peak is the dense TF32 tensor-core rate: 494.7 TFLOP/s (SXM H100, H200;
378 for H100 PCIe), not the 67 TFLOP/s of non-tensor FP32 (which would overstate the
utilization 7x) nor the 989 TFLOP/s of dense BF16. On the CPU there is no default: n/a.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

import calligrax  # noqa: F401  (sets the CPU XLA flag before jax creates its backend)
from calligrax import cli
from calligrax.errors import ConfigError
from calligrax.policy import augment, loss, model, nn, normalize
from calligrax.policy.config import ModelConfig
from calligrax.policy.inputs import Batch
from calligrax.train.config import resolve_config


def _named_model(name: str) -> ModelConfig:
    """The model of a named config (`calligrax/configs/NAME.json`)."""
    return resolve_config([name]).model


CONFIGS = {"default": lambda: _named_model("default"), "full": lambda: _named_model("full")}
# Dense TF32 tensor-core peaks, TFLOP/s (NVIDIA datasheets; the "with sparsity" figures
# are twice these).
TF32_DENSE_TFLOPS = {"H100 PCIe": 378.0, "H100": 494.7, "H200": 494.7}


def default_peak_tflops(device_kind: str) -> tuple[float | None, str]:
    """(peak TFLOP/s, what it is) for a device kind, or (None, why not)."""
    for name, peak in TF32_DENSE_TFLOPS.items():
        if name in device_kind:
            return peak, f"{name} dense TF32 tensor cores (float32 at XLA's default precision)"
    return None, f"no default peak for {device_kind!r}; pass --peak-tflops"


def synthetic_batch(key: jax.Array, cfg: ModelConfig, batch_size: int) -> Batch:
    """A random training batch as the loader would ship it: uint8 images, float poses."""
    k_img, k_next, k_trans, k_quat, k_glyph, k_tn, k_qn, k_uv, k_aim = jax.random.split(key, 9)
    b, t, s = batch_size, cfg.window, cfg.image_size

    def poses(k_t, k_q, shape):
        quat = jax.random.normal(k_q, (*shape, 4)) + jnp.array([4.0, 0, 0, 0])
        quat = quat / jnp.linalg.norm(quat, axis=-1, keepdims=True)
        return jnp.concatenate([jax.random.normal(k_t, (*shape, 3)), quat], axis=-1)

    return Batch(
        image_BxTxHxWx3=jax.random.randint(k_img, (b, t, s, s, 3), 0, 256).astype(jnp.uint8),
        pose_BxTx7=poses(k_trans, k_quat, (b, t)),
        glyph_BxGxG=jax.random.uniform(k_glyph, (b, cfg.glyph_size, cfg.glyph_size)),
        time_BxT=jnp.broadcast_to(jnp.arange(t, dtype=jnp.float32) / 200.0, (b, t)),
        pen_uv_Bx2=jax.random.uniform(k_uv, (b, 2)) if cfg.glimpse else None,
        glimpse_BxGxG=(
            jax.random.uniform(k_glyph, (b, cfg.glyph_size, cfg.glyph_size))
            if cfg.glimpse_ahead
            else None
        ),
        aim_Bx3=jax.random.normal(k_aim, (b, 3)) if cfg.aim else None,
        next_pose_Bx7=poses(k_tn, k_qn, (b,)),
        next_image_BxHxWx3=jax.random.randint(k_next, (b, s, s, 3), 0, 256).astype(jnp.uint8),
        next_pen_down_B=(jax.random.uniform(k_glyph, (b,)) < 0.3).astype(jnp.float32),
    )


def make_train_step(
    cfg: ModelConfig,
    loss_cfg: loss.LossConfig,
    aug_cfg: augment.AugmentConfig,
    optimizer: optax.GradientTransformation,
):
    """train_step((params, opt_state), batch_uint8, key, step) -> ((params, opt_state), loss)."""

    def train_step(state, batch_u8: Batch, key: jax.Array, step: jax.Array):
        params, opt_state = state
        k_aug, k_loss = jax.random.split(jax.random.fold_in(key, step))
        batch = dataclasses.replace(
            batch_u8,
            image_BxTxHxWx3=normalize.image_in(batch_u8.image_BxTxHxWx3),
            next_image_BxHxWx3=normalize.image_in(batch_u8.next_image_BxHxWx3),
        )
        batch = augment.augment(k_aug, aug_cfg, batch)
        grad_fn = jax.value_and_grad(loss.loss_fn, has_aux=True)
        (value, _), grads = grad_fn(params, cfg, loss_cfg, batch, k_loss)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    return jax.jit(train_step, donate_argnums=0)


def lstm_flops_missed(cfg: ModelConfig, batch_size: int) -> float | None:
    """The flops XLA's cost analysis misses in the LSTM scans of one train step (see top)."""
    shapes = jax.eval_shape(lambda k: model.init_policy(k, cfg), jax.random.key(0))
    sub = {"lstm": shapes["lstm"], "latent_head": shapes["latent_head"]}
    f32 = jnp.float32
    glyph = jax.ShapeDtypeStruct((batch_size, cfg.glyph_dim), f32)

    def lstm_cost(window: int) -> float | None:
        def f(p, z, g):
            return jnp.sum(model.predict_latent(p, cfg, z, g))

        z = jax.ShapeDtypeStruct((batch_size, window, cfg.latent_dim), f32)
        grad = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2)))
        return _flops(grad.lower(sub, z, glyph).compile())

    def head(p, h):
        return jnp.sum(nn.dense(p, h))

    lstm_out = cfg.lstm_hidden * (2 if cfg.bidirectional else 1)
    h = jax.ShapeDtypeStruct((batch_size, lstm_out), f32)
    head_grad = jax.jit(jax.value_and_grad(head, argnums=(0, 1)))
    costs = [
        lstm_cost(1),
        lstm_cost(cfg.window),
        _flops(head_grad.lower(sub["latent_head"], h).compile()),
    ]
    if None in costs:
        return None
    one, full, head_cost = costs
    w = cfg.window
    return max(0.0, w * one - full - (w - 1) * head_cost)


def _flops(compiled) -> float | None:
    """XLA's flop count of a compiled function (dict, or list of dicts on older jax)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def bench_one(name: str, batch_size: int, steps: int, repeats: int, warmup: int, peak):
    """Times one (config, batch size); returns the result row."""
    cfg = CONFIGS[name]()
    k_init, k_data, k_step = jax.random.split(jax.random.key(0), 3)
    params = model.init_policy(k_init, cfg)
    optimizer = optax.adam(1e-3)
    state = (params, optimizer.init(params))
    batch = synthetic_batch(k_data, cfg, batch_size)
    jitted = make_train_step(cfg, loss.LossConfig(), augment.AugmentConfig(), optimizer)

    t0 = time.perf_counter()
    compiled = jitted.lower(state, batch, k_step, jnp.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    xla_flops = _flops(compiled)
    missed = lstm_flops_missed(cfg, batch_size)
    flops = None if xla_flops is None or missed is None else xla_flops + missed

    step_index = 0

    def run(state):
        nonlocal step_index
        for _ in range(steps):
            state, value = compiled(state, batch, k_step, jnp.int32(step_index))
            step_index += 1
        jax.block_until_ready(state)
        return state, value

    for _ in range(warmup):
        state, value = run(state)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, value = run(state)
        times.append(time.perf_counter() - t0)
    if not np.isfinite(float(value)):
        raise ConfigError(f"{name} at batch {batch_size}: the loss became {float(value)}")
    step_s = statistics.median(times) / steps
    flops_per_sample = None if flops is None else flops / batch_size
    achieved = None if flops is None else flops / step_s / 1e12
    return dict(
        config=name,
        batch=batch_size,
        params=nn.count_params(params),
        compile_s=compile_s,
        step_ms=1e3 * step_s,
        step_ms_runs=[1e3 * t / steps for t in times],
        samples_per_s=batch_size / step_s,
        gflops_per_sample=None if flops_per_sample is None else flops_per_sample / 1e9,
        xla_gflops_per_sample=None if xla_flops is None else xla_flops / batch_size / 1e9,
        lstm_correction_gflops_per_sample=None if missed is None else missed / batch_size / 1e9,
        achieved_tflops=achieved,
        peak_fraction=None if achieved is None or peak is None else achieved / peak,
        final_loss=float(value),
    )


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def main(argv=None) -> int:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32])
    parser.add_argument("--configs", nargs="+", choices=sorted(CONFIGS), default=["default"])
    parser.add_argument("--steps", type=int, default=10, help="train steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs (median)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first")
    parser.add_argument("--peak-tflops", type=float, default=None)
    parser.add_argument("--json", default=None, help="write the results here")
    args = parser.parse_args(argv)
    for flag in ("steps", "repeats"):
        if getattr(args, flag) < 1:
            raise ConfigError(f"--{flag}={getattr(args, flag)}: must be >= 1")
    if min(args.batch_sizes) < 1:
        raise ConfigError(f"--batch-sizes {args.batch_sizes}: every batch size must be >= 1")

    device = jax.devices()[0]
    if args.peak_tflops is not None:
        peak, peak_source = args.peak_tflops, "--peak-tflops"
    else:
        peak, peak_source = default_peak_tflops(device.device_kind)
    print(f"device: {device.device_kind} ({device.platform}), jax {jax.__version__}")
    print(f"peak: {_fmt(peak, '.1f')} TFLOP/s ({peak_source})")

    rows = []
    header = (
        f"{'config':8} {'batch':>5} {'params':>9} {'compile s':>9} {'step ms':>9} "
        f"{'samples/s':>10} {'GFLOP/sample':>12} {'TFLOP/s':>8} {'of peak':>8}"
    )
    print(header)
    for name in args.configs:
        for batch_size in args.batch_sizes:
            r = bench_one(name, batch_size, args.steps, args.repeats, args.warmup, peak)
            rows.append(r)
            frac = None if r["peak_fraction"] is None else 100 * r["peak_fraction"]
            print(
                f"{name:8} {batch_size:5d} {_fmt(r['params'], 'd'):>9} {r['compile_s']:9.1f} "
                f"{r['step_ms']:9.2f} {r['samples_per_s']:10.1f} "
                f"{_fmt(r['gflops_per_sample'], '.4f'):>12} {_fmt(r['achieved_tflops'], '.4f'):>8} "
                f"{_fmt(frac, '.2f') + ('%' if frac is not None else ''):>8}",
                flush=True,
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                dict(
                    device_kind=device.device_kind,
                    platform=device.platform,
                    jax=jax.__version__,
                    python=platform.python_version(),
                    xla_flags=os.environ.get("XLA_FLAGS", ""),
                    peak_tflops=peak,
                    peak_source=peak_source,
                    steps=args.steps,
                    repeats=args.repeats,
                    warmup=args.warmup,
                    rows=rows,
                ),
                f,
                indent=2,
            )
        print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    cli.run_main(main)
