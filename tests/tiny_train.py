"""The tiny training config and fake demonstrations of the training tests."""

from __future__ import annotations

import json

import numpy as np
from helpers import WHOLE_GLYPH, WHOLE_GLYPH_RULES

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.data import demo as data_demo
from calligrax.policy.config import ModelConfig
from calligrax.train.config import (
    DaggerConfig,
    DataConfig,
    OptimConfig,
    TrainConfig,
    apply_overrides,
)
from calligrax.world import engine as world_engine
from calligrax.world import scene

CHARS = "一人"
PHYSICS = world_engine.physics_meta(scene.load_model())
T = 12
SIZE = 16


def tiny_config(tmp_path, **overrides) -> TrainConfig:
    cfg = TrainConfig(
        data=DataConfig(
            demos=str(tmp_path), characters=CHARS, per_character=3, val_per_character=1,
            val_windows=8,
        ),
        model=ModelConfig(
            image_size=SIZE, channels=(4, 8), fpn_channels=4, glyph_size=SIZE,
            glyph_channels=(4,), glyph_dim=4, encoder_hidden=8, latent_dim=4, lstm_hidden=8,
            decoder_hidden=8, window=3, **WHOLE_GLYPH,
        ),
        optim=OptimConfig(lr=3e-3, warmup_steps=2),
        dagger=DaggerConfig(rounds=0), steps=6, batch_size=4, log_every=1, ckpt_every=3,
        eval_every=3, keep_checkpoints=0, rules=WHOLE_GLYPH_RULES,
        name="tiny",
    )  # fmt: skip
    return apply_overrides(cfg, *overrides.values()) if overrides else cfg


def fake_demo(char: str, index: int) -> data_demo.Demo:
    rng = np.random.default_rng(ord(char) + 7 * index)
    xyz = np.array([0.42, 0.0, 0.01]) + np.cumsum(rng.normal(0, 0.002, (T, 3)), axis=0)
    quat = rng.normal(0, 0.05, (T, 4)) + [1, 0, 0, 0]
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    pose = np.concatenate([xyz, quat], axis=1).astype(np.float32)
    command = pose + np.array([0.001, 0, 0, 0, 0, 0, 0], np.float32)  # a lead of 1 mm in x
    return data_demo.Demo(
        char=char, style_seed=index, perturbation_seed=0, lighting_scale=0.0, pose_scale=0.0,
        control_hz=20.0,
        pose_Tx7=pose,
        image_TxHxWx3=rng.integers(0, 256, (T, SIZE, SIZE, 3), dtype=np.uint8),
        qpos_Tx7=np.zeros((T, 7), np.float32),
        compression_T=np.where((np.arange(T) >= 3) & (np.arange(T) < 8), 0.0015, 0.0).astype(np.float32),
        canvas_HxW=np.full((8, 8), 255, np.uint8),
        version="test",
        extra={
            "expert_pose_Tx7": json.dumps(command.tolist()),
            "expert_pen_down_T": "".join("1" if 3 <= k < 8 else "0" for k in range(T)),
            "physics": PHYSICS,
        },
    )  # fmt: skip
