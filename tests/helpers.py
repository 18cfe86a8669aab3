"""Shared test helpers: the tiny model configs, random parameters built without a compile and
fake checkpoints of them."""

from __future__ import annotations

import dataclasses
import functools
import os
import socket
import subprocess

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.policy import model, normalize
from calligrax.policy.config import ModelConfig
from calligrax.policy.rules import PlannerRules
from calligrax.task import expert, glyphs
from calligrax.train import checkpoint, optim
from calligrax.train.config import DaggerConfig, DataConfig, TrainConfig, resolve_config
from calligrax.world import episodes, scene

WHOLE_GLYPH = dict(glimpse=False, stroke_guide=False, glimpse_ahead=0.0)
"""The paper's whole-glyph conditioning: the tiny models leave the default's extensions off
unless a test turns them on."""
WHOLE_GLYPH_RULES = PlannerRules(lift_at_end=None, lead_on=None, approach=None)
"""The default rules but the three that follow a stroke's progress (the lift at its end, the
lead on, the approach), which a `WHOLE_GLYPH` model cannot have."""

# The tiny policy of the model and loss tests: one config, so their jit compiles are shared.
TINY_MODEL = ModelConfig(
    image_size=16,
    channels=(4, 8),
    fpn_channels=4,
    glyph_size=8,
    glyph_channels=(4,),
    glyph_dim=4,
    encoder_hidden=16,
    latent_dim=4,
    lstm_hidden=8,
    decoder_hidden=16,
    window=3,
    **WHOLE_GLYPH,
)


def random_params(cfg: ModelConfig, seed: int = 0):
    """Random params with `init_policy`'s structure and shapes, filled by NumPy.

    Weights ~ N(0, 1/fan_in), biases ~ N(0, 0.1^2), norm scales 1 + N(0, 0.1^2); the pose
    head as in `init_policy`: tiny last layer, identity-quaternion bias. Only the shapes are
    traced (`jax.eval_shape`), nothing compiles.
    """
    shapes = jax.eval_shape(lambda k: model.init_policy(k, cfg), jax.random.key(0))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        n = rng.standard_normal(leaf.shape)
        if leaf.ndim >= 2:
            return n / np.sqrt(np.prod(leaf.shape[:-1]))
        return 1.0 + 0.1 * n if path[-1].key == "scale" else 0.1 * n

    params = jax.tree_util.tree_map_with_path(fill, shapes)
    last = params["pose_decoder"][f"dense_{len(params['pose_decoder']) - 1}"]
    last["w"] = 0.01 * last["w"]
    last["b"] = np.array([0, 0, 0, 1, 0, 0, 0], np.float64)
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)


@functools.cache
def reference_plan() -> expert.Plan:
    """The expert's nominal plan of 一 in the default writing box (what evaluation scores against)."""
    return episodes.reference_plan(scene.load_model(), glyphs.load_glyph("一"), glyphs.WritingBox())


# The tiny policy of the evaluation tests: it sees the 16x16 camera of their small engines.
EVAL_MODEL = ModelConfig(
    image_size=16, channels=(4, 8), fpn_channels=4, glyph_size=16, glyph_channels=(4,),
    glyph_dim=4, encoder_hidden=8, latent_dim=4, lstm_hidden=8, decoder_hidden=8, window=3,
    **WHOLE_GLYPH,
)  # fmt: skip
NORM = normalize.Normalization(  # host arrays: importing this starts no JAX backend
    pose_mean_3=np.array([0.42, 0.0, 0.01], np.float32),
    pose_std_3=np.array([0.03, 0.03, 0.01], np.float32),
)


PLAIN_RULES = resolve_config(["plain"]).rules
"""The rules plain cloning writes with (configs/plain.json): the default's, the lift floors on
and the three that follow a stroke's progress off (which the tiny whole-glyph models cannot
have)."""


def tiny_policy_config(characters: str = "一人", **model_overrides) -> TrainConfig:
    """A training config of `EVAL_MODEL` (with overrides) trained on `characters`."""
    return TrainConfig(
        data=DataConfig(characters=characters),
        model=dataclasses.replace(EVAL_MODEL, **model_overrides),
        steps=10,
        dagger=DaggerConfig(rounds=0),
        rules=WHOLE_GLYPH_RULES,
        name="tiny",
    )


def save_fake_checkpoint(run_dir, cfg: TrainConfig, step: int = 10):
    """A checkpoint of random parameters with the config's shapes (`random_params`: built from
    shapes, no compile)."""
    params = random_params(cfg.model)
    params_spec = jax.eval_shape(lambda: params)
    layout = optim.ParamLayout.of(params_spec)
    optimizer = optim.make_optimizer(cfg.optim, cfg.steps, layout)
    opt_spec = jax.eval_shape(optimizer.init, jax.ShapeDtypeStruct((layout.size,), jnp.float32))
    opt_state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), opt_spec)
    run_dir.mkdir(parents=True, exist_ok=True)
    return checkpoint.save_checkpoint(
        run_dir, step, params, opt_state, jax.random.key(1), cfg, NORM
    )


def run_processes(
    cmd: list[str], n: int = 2, env: dict | None = None, timeout: float = 900
) -> None:
    """Runs `cmd` as n jax.distributed processes over localhost (JAX_* variables of
    `calligrax.devices`) and asserts that each exits 0."""
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    base = {**os.environ, **(env or {})}
    procs = [
        subprocess.Popen(
            cmd,
            env={
                **base,
                "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                "JAX_NUM_PROCESSES": str(n),
                "JAX_PROCESS_ID": str(i),
            },
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )  # fmt: skip
        for i in range(n)
    ]
    for p in procs:
        out, _ = p.communicate(timeout=timeout)
        assert p.returncode == 0, out[-3000:]
