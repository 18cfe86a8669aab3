"""rollouts.mp4: the episodes re-rendered at video size from their recorded joints."""

from __future__ import annotations

import dataclasses
import weakref
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from calligrax.eval.config import EvalConfig
from calligrax.viz import figures
from calligrax.world import engine as world_engine
from calligrax.world import ink, perturb, render

# --------------------------------------------------------------------------------------------
# The video.

_VIDEO_FNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _video_step(engine: world_engine.Engine, size: int):
    """jit(vmap(step)): (pert, qpos_8, canvas, prev_sample_4) -> (image, canvas, sample_4), per
    seed; qpos_8 is the 7 arm joints and the pen's compression, sample_4 the brush's
    (`engine.brush_sample`) at qpos_8, prev_sample_4 the last frame's."""
    cache = _VIDEO_FNS.setdefault(engine, {})
    if size in cache:
        return cache[size]
    ids, m0, ink_cfg = engine.ids, engine.mjx_model, engine.cfg.ink
    render_cfg = dataclasses.replace(engine.cfg.render, height=size, width=size)

    def step(pert, qpos_8, canvas_HxW, prev_sample_4):
        m = perturb.apply_to_model(m0, pert, ids)
        d = render.kinematics(m, mjx.make_data(m).replace(qpos=qpos_8))
        sample_4 = world_engine.brush_sample(d, ids)
        canvas_HxW = ink.deposit_samples(
            canvas_HxW, jnp.stack([prev_sample_4, sample_4]), d.xpos[ids.paper_body],
            d.xmat[ids.paper_body], ink_cfg,
        )  # fmt: skip
        image = render.render(m, d, canvas_HxW, pert.lighting, ids.camera, ids, render_cfg)
        return image, canvas_HxW, sample_4

    cache[size] = jax.jit(jax.vmap(step))
    return cache[size]


def _video_frames(
    engine: world_engine.Engine,
    cfg: EvalConfig,
    char: str,
    pert: perturb.Perturbation,
    labels: Sequence[str],
    qpos_VxTx8: np.ndarray,
    final_canvas_VxHxW: np.ndarray,
    paper_xy_Vx2: np.ndarray,
):
    """Yields the video frames (RGB) of V episodes of one character, one row per episode."""
    size = cfg.video_size
    step = _video_step(engine, size)
    n_video, n_steps = qpos_VxTx8.shape[:2]
    canvas = jnp.zeros((n_video, engine.cfg.ink.size, engine.cfg.ink.size), jnp.float32)
    qpos = jnp.asarray(qpos_VxTx8, jnp.float32)
    hz = engine.cfg.control_hz

    def frame(images, canvases, t):
        rows = []
        for v in range(n_video):
            scene_img = np.array(images[v])
            box = ink.box_image(
                canvases[v], cfg.box.center_xy, cfg.box.size, tuple(paper_xy_Vx2[v]),
                engine.cfg.ink, size_px=size,
            )  # fmt: skip
            box = figures.to_rgb(box).copy()
            figures.put_text(scene_img, f"U+{ord(char):04X} {labels[v]}", (4, 14),
                             background=(255, 255, 255))  # fmt: skip
            figures.put_text(box, f"t = {t / hz:5.2f} s", (4, 14), background=(255, 255, 255))
            rows.append(figures.hstack([scene_img, box]))
        return figures.vstack(rows)

    images = None
    # The first frame inks from its own sample (a segment of length 0): one step to get it.
    _, _, sample = step(pert, qpos[:, 0], canvas, jnp.zeros((n_video, 4), jnp.float32))
    for t in range(n_steps):
        images, canvas, sample = step(pert, qpos[:, t], canvas, sample)
        last = frame(np.asarray(images), np.asarray(canvas), t)
        yield last
    held = frame(np.asarray(images), final_canvas_VxHxW, n_steps - 1)
    for _ in range(int(round(cfg.video_hold_s * hz))):
        yield held


def write_video(path: Path, engine, cfg: EvalConfig, parts, labels) -> None:
    size = cfg.video_size
    width, height = 2 * size, len(labels) * size
    with figures.Mp4Writer(path, engine.cfg.control_hz, (width, height)) as writer:
        for char, pert, qpos, canvases, paper_xy in parts:
            for frame in _video_frames(engine, cfg, char, pert, labels, qpos, canvases, paper_xy):
                writer.write(frame)
