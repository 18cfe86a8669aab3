"""Closed-loop episodes: the plan they are measured against, their length, their rollout
and their scores, in one place for evaluation, `calligrax.write` and DAgger's rounds.

An episode writes one character from the home pose under one perturbation. Its reference is
the expert's nominal plan (`reference_plan`); it runs `EPISODE_FACTOR` times that plan's
length (`episode_steps`), as the policy may be slower than the expert; its canvas is cut
from the sheet at the writing box's world place (`writing_box`) and scored against KanjiVG
and the reference (`score_episode`).

Any number of episodes, of any characters and lengths, go through `rollout` together: they
are sorted by length and cut into rollouts of at most `batch` episodes (one shape, so the
engine compiles once), each as long as its longest episode (on the CPU, episodes of one
length only: `length_groups`, two rollouts at a time: `concurrent_rollouts`); an episode that
is done stops inking (`Engine.rollout`'s `steps_B`) and its rows after its end repeat its
last one (docs/decisions.md#one-rollout).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from calligrax import _platform, devices
from calligrax.task import expert, glyphs, metrics
from calligrax.world import cell, ink
from calligrax.world import engine as world_engine

EPISODE_FACTOR = 1.25
"""An episode runs this many times the expert's nominal plan."""

CPU_BATCH = 128
"""The most episodes per rollout on the CPU where none is asked for."""
ACCELERATOR_BATCH = 4096
"""The same on a GPU (docs/decisions.md#one-rollout)."""
SCORING_THREADS = min(16, os.cpu_count() or 1)
"""Threads that score episodes."""


def on_cpu() -> bool:
    """Whether rollouts run on the CPU (where they group episodes by length)."""
    return jax.default_backend() == "cpu"


def default_batch() -> int:
    """The most episodes per rollout on this machine's default device."""
    return CPU_BATCH if on_cpu() else ACCELERATOR_BATCH


# --------------------------------------------------------------------------------------------
# The reference, the length, the writing box.


def reference_plan(mj_model, glyph: glyphs.Glyph, box: glyphs.WritingBox) -> expert.Plan:
    """The expert's nominal plan of `glyph` from the home pose onto the nominal sheet."""
    return expert.plan(
        glyph, box, start_tip_3=cell.home_tip(mj_model), paper_z=cell.paper_z(mj_model)
    )


def episode_steps(
    reference: expert.Plan, factor: float = EPISODE_FACTOR, max_steps: int | None = None
) -> int:
    """Control steps of an episode: the reference's length x `factor`, capped at `max_steps`."""
    n_steps = math.ceil(factor * reference.num_steps)
    return n_steps if max_steps is None else min(n_steps, max_steps)


def writing_box(
    canvas_HxW: np.ndarray,
    box: glyphs.WritingBox,
    paper_xy: tuple[float, float],
    ink_cfg: ink.InkConfig,
) -> np.ndarray:
    """The final writing box of an episode: (N, N) uint8, 255 paper, 0 ink, row 0 the
    character's top (`ink.box_image`, as `calligrax.expert` saves it); a diverged canvas's
    non-finite texels count as paper (NaN, -inf) or full ink (+inf)."""
    canvas = np.nan_to_num(canvas_HxW, nan=0.0, posinf=1.0, neginf=0.0)
    return ink.box_image(canvas, box.center_xy, box.size, tuple(paper_xy), ink_cfg)


# --------------------------------------------------------------------------------------------
# Scores.


def score_episode(
    tip_Tx3: np.ndarray,
    box_image_NxN: np.ndarray,
    glyph: glyphs.Glyph,
    reference: expert.Plan,
    paper_z: float,
    box: glyphs.WritingBox = glyphs.WritingBox(),
    score_cfg: metrics.ScoreConfig = metrics.ScoreConfig(),
    glyph_reference: metrics.GlyphReference | None = None,
) -> dict:
    """The canvas and trajectory scores of one episode (`calligrax.eval.run`'s docstring).

    Args:
      tip_Tx3: measured tip position per control step of the episode, world m (row 0: the
        initial state).
      box_image_NxN: the final writing box, uint8, 255 paper, 0 ink (`writing_box`).
      glyph: the character.
      reference: the expert's nominal plan (its tip and pen-down flags per control step).
      paper_z: world height of this episode's paper surface, m.
      box: the writing box.
      score_cfg: score thresholds.
      glyph_reference: `metrics.glyph_reference` of the glyph, when already built.

    Returns:
      `metrics.score_canvas`'s fields, `dtw_mm`, `first_departure_step`, `departed`,
      `finite` (the whole tip path is finite) and `pen_down_steps`.
    """
    scores = metrics.score_canvas(box_image_NxN, glyph, box.size, score_cfg, glyph_reference)
    tip = np.asarray(tip_Tx3, np.float64)
    bad = np.nonzero(~np.isfinite(tip).all(axis=1))[0]
    n_ok = int(bad[0]) if len(bad) else len(tip)
    tip_xy, down = tip[:n_ok, :2], tip[:n_ok, 2] < paper_z
    expert_xy = reference.pose_Tx7[:, :2]
    expert_down = reference.pen_down_T
    if n_ok and down.any() and expert_down.any():
        dtw = metrics.dtw_mm(tip_xy[down], expert_xy[expert_down])
    else:
        dtw = math.nan
    # Departure counts from the expert's first pen-down step (the approach is left out).
    t0 = int(np.argmax(expert_down)) if expert_down.any() else 0
    departure = -1
    if n_ok > t0:
        step = metrics.first_departure_step(
            tip_xy[t0:], expert_xy[t0:], score_cfg.leave_tol_mm / 1e3
        )
        departure = step + t0 if step >= 0 else -1
    if n_ok < len(tip) and departure < 0:
        departure = max(n_ok, t0)  # diverged: departed where the path stopped being finite
    scores.update(
        dtw_mm=dtw,
        first_departure_step=departure,
        departed=departure >= 0,
        finite=n_ok == len(tip),
        pen_down_steps=int(down.sum()),
    )
    return scores


def score_episodes(
    tip_BxTx3: np.ndarray,
    box_images_BxNxN: np.ndarray,
    glyph: glyphs.Glyph,
    reference: expert.Plan,
    paper_z_B: np.ndarray,
    box: glyphs.WritingBox = glyphs.WritingBox(),
    score_cfg: metrics.ScoreConfig = metrics.ScoreConfig(),
) -> list[dict]:
    """`score_episode` of B episodes of one character: the glyph's reference built once, the
    episodes scored on a thread each of the host's cores (OpenCV and NumPy release the GIL)."""
    glyph_ref = metrics.glyph_reference(glyph, box_images_BxNxN.shape[-1], box.size, score_cfg)

    def one(b: int) -> dict:
        return score_episode(
            tip_BxTx3[b], box_images_BxNxN[b], glyph, reference, float(paper_z_B[b]), box,
            score_cfg, glyph_ref,
        )  # fmt: skip

    with concurrent.futures.ThreadPoolExecutor(SCORING_THREADS) as pool:
        return list(pool.map(one, range(len(box_images_BxNxN))))


# --------------------------------------------------------------------------------------------
# Rollouts of many episodes.


def length_groups(
    steps_B: Sequence[int], batch: int | None, mix_lengths: bool = True
) -> list[np.ndarray]:
    """Episode indices per rollout, longest first, at most `batch` a rollout (None: all).

    With `mix_lengths` episodes of any lengths share a rollout, which runs as long as its
    longest (a GPU, whose step costs nearly the same for few episodes as for many); without,
    a rollout holds episodes of one length only (the CPU, where every episode a step costs).
    Every rollout is padded to the largest one's size with repeats of its last index, so that
    all have one shape and the engine compiles once.
    """
    steps_B = np.asarray(steps_B)
    order = np.argsort(-steps_B, kind="stable")
    classes = [order] if mix_lengths else [order[steps_B[order] == t] for t in
                                           sorted(set(steps_B.tolist()), reverse=True)]  # fmt: skip
    size = max(len(c) for c in classes) if batch is None else batch
    chunks = [c[i : i + size] for c in classes for i in range(0, len(c), size)]
    size = max(len(c) for c in chunks)
    return [np.concatenate([c, np.full(size - len(c), c[-1])]) for c in chunks]


def rollout_groups(steps_B: Sequence[int], batch: int | None = None) -> list[np.ndarray]:
    """The rollouts `rollout` makes of episodes of `steps_B` on this machine: `length_groups`
    of at most `batch` (None: `default_batch()`), lengths mixed except on the CPU."""
    return length_groups(steps_B, batch or default_batch(), mix_lengths=not on_cpu())


@dataclasses.dataclass(frozen=True)
class Episodes:
    """What `rollout` returns: every episode's outputs, in the order asked for.

    Attributes:
      rollout: the episodes as one `world_engine.Rollout` (leading axis B, T the longest
        episode; an episode's rows after its own `steps_B` repeat its last one); its seconds
        the wall time of them all, its IK seconds the rollouts' sum.
      steps_B: each episode's control steps, int (B,).
      timing: one entry per rollout: episodes, steps, seconds, IK seconds, env-steps/s.
    """

    rollout: world_engine.Rollout
    steps_B: np.ndarray
    timing: list[dict]


_PATHS = ("pose_BxTx7", "qpos_BxTx7", "compression_BxT", "target_BxTx7", "image_BxTxHxWx3",
          "trace")  # fmt: skip
"""The `Rollout` fields with a time axis."""


def concurrent_rollouts(engine: world_engine.Engine) -> int:
    """How many rollouts `rollout` runs at once: on the CPU two, one per core of two or more
    (a rollout leaves a quarter of two cores idle: docs/decisions.md#cpu-rollout-threads),
    unless the IK runs on the host (its time is counted per engine); elsewhere one."""
    if not on_cpu() or engine.cfg.ik_backend != "graph" or jax.process_count() > 1:
        return 1
    return min(2, _platform.cpu_cores())


def rollout(
    engine: world_engine.Engine,
    planner: world_engine.Planner,
    state: Any,
    pert,
    steps_B: Sequence[int],
    batch: int | None = None,
    progress: bool = False,
    shares: Path | None = None,
) -> Episodes | None:
    """Rolls out B episodes of any lengths in as few rollouts as `batch` allows, up to
    `concurrent_rollouts` of them at once (threads; the first alone until it has compiled).

    With several processes each rolls out its share of every rollout (`devices.share`) and
    process 0 gathers them through `shares`, a folder they share; the others get None.

    Args:
      engine: the batched engine.
      planner: the per-seed planner; `state`, `pert`: its batched initial states and the
        episodes' perturbations (leading axis B).
      steps_B: each episode's control steps (including the initial state).
      batch: the most episodes per rollout (None: `default_batch()`).
      progress: show a progress bar over the rollouts' control steps.
      shares: the processes' shared folder (several processes only).
    """
    from tqdm.auto import tqdm  # noqa: PLC0415

    t0 = time.perf_counter()
    steps_B = np.asarray(steps_B, int)
    n = len(steps_B)
    groups = rollout_groups(steps_B, batch)
    t_max = int(steps_B.max())
    lengths = [int(steps_B[g].max()) for g in groups]
    paths: dict[str, Any] | None = None
    canvas_BxHxW = None
    timing: dict[int, dict] = {}
    bar = tqdm(total=sum(t - 1 for t in lengths), desc=f"rollout ({len(groups)} of "
               f"{len(groups[0])} episodes)", unit="step", disable=not progress)  # fmt: skip
    lock = threading.Lock()

    def advance(steps: int) -> None:
        with lock:
            bar.update(steps)

    def run(gi: int, compiled: threading.Event | None = None):
        idx = devices.share(groups[gi])

        def on_chunk(steps: int) -> None:
            advance(steps)
            if compiled is not None:
                compiled.set()

        result = engine.rollout(
            planner,
            jax.tree.map(lambda x, idx=idx: x[idx], state),
            jax.tree.map(lambda x, idx=idx: x[idx], pert),
            lengths[gi],
            steps_B=steps_B[idx],
            on_chunk=on_chunk,
        )
        return gi, idx, result

    def merge(gi: int, idx: np.ndarray, result: world_engine.Rollout) -> None:
        nonlocal paths, canvas_BxHxW
        group, t_group = groups[gi], lengths[gi]
        mine = {k: getattr(result, k) for k in _PATHS if getattr(result, k) is not None}
        leaves, treedef = jax.tree.flatten(mine)
        flat = {"canvas": result.canvas_BxHxW, **{f"leaf{i}": x for i, x in enumerate(leaves)}}
        every = devices.gather_shares(flat, len(group), shares, f"group{gi}")
        if every is None:  # another process's share: process 0 has it now
            return
        canvas = every.pop("canvas")
        got = treedef.unflatten([every[f"leaf{i}"] for i in range(len(leaves))])
        if canvas_BxHxW is None:
            canvas_BxHxW = np.empty((n, *canvas.shape[1:]), canvas.dtype)
            paths = jax.tree.map(lambda x: np.empty((n, t_max, *x.shape[2:]), x.dtype), got)
        canvas_BxHxW[group] = canvas

        def put(dst, src):
            dst[group, :t_group] = src[:, :t_group]
            return dst

        paths = jax.tree.map(put, paths, got)
        timing[gi] = {
            "episodes": len(idx),
            "steps": t_group,
            "seconds": result.seconds,
            "ik_seconds": result.ik_seconds,
            "env_steps_per_s": float((steps_B[idx] - 1).sum() / result.seconds),
        }

    workers = min(concurrent_rollouts(engine), len(groups))
    if workers == 1:
        for gi in range(len(groups)):
            merge(*run(gi))
    else:
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:
            compiled = threading.Event()
            first = pool.submit(run, 0, compiled)
            # The others start once the first chunk has run (its compilation is theirs too).
            while not compiled.wait(0.2) and not first.done():
                pass
            if first.done():
                first.result()  # raises what stopped it
            pending = [first, *(pool.submit(run, gi) for gi in range(1, len(groups)))]
            for future in concurrent.futures.as_completed(pending):
                merge(*future.result())
    bar.close()
    if paths is None:
        return None
    paths = jax.tree.map(lambda x: _hold_last(x, steps_B), paths)
    merged = world_engine.Rollout(
        **{k: paths.get(k) for k in _PATHS},
        canvas_BxHxW=canvas_BxHxW,
        seconds=time.perf_counter() - t0,
        ik_seconds=sum(t["ik_seconds"] for t in timing.values()),
    )
    return Episodes(merged, steps_B, [timing[gi] for gi in sorted(timing)])


def _hold_last(x_BxT: np.ndarray, steps_B: np.ndarray) -> np.ndarray:
    """Rows at and after each episode's `steps_B` set to its last row."""
    for b, t in enumerate(steps_B):
        x_BxT[b, t:] = x_BxT[b, t - 1]
    return x_BxT
