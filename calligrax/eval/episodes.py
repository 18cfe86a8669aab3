"""The perturbations of an evaluation, its rollout groups, and one episode's scores."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from calligrax.eval.config import CONDITIONS, EvalConfig
from calligrax.task import expert, glyphs, metrics
from calligrax.viz import figures
from calligrax.world import engine as world_engine
from calligrax.world import ink, perturb

# Per-episode fields of report.json that are not scores (left out of the aggregates).
EPISODE_INFO = ("seed", "canvas", "paper_offset_mm")


# --------------------------------------------------------------------------------------------
# Scoring.


def nan_to_none(obj: Any) -> Any:
    """JSON-ready: NaN -> None, tuples -> lists, NumPy scalars -> Python."""
    if isinstance(obj, dict):
        return {k: nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [nan_to_none(v) for v in obj]
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return None if math.isnan(obj) else float(obj)
    return obj


def score_episode(
    tip_Tx3: np.ndarray,
    box_image_NxN: np.ndarray,
    glyph: glyphs.Glyph,
    reference: expert.Plan,
    paper_z: float,
    cfg: EvalConfig,
) -> dict:
    """The canvas and trajectory scores of one episode (definitions in the module docstring).

    Args:
      tip_Tx3: measured tip position per control step, world m (row 0: the initial state).
      box_image_NxN: the final writing box, uint8, 255 paper, 0 ink (`ink.box_image`).
      glyph: the character.
      reference: the expert's nominal plan (its tip and pen-down flags per control step).
      paper_z: world height of this episode's paper surface, m.
      cfg: the evaluation config (box size, thresholds).

    Returns:
      `metrics.score_canvas`'s fields, `dtw_mm`, `first_departure_step`, `departed`,
      `finite` (the whole tip path is finite) and `pen_down_steps`.
    """
    scores = metrics.score_canvas(box_image_NxN, glyph, cfg.box.size, cfg.score)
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
            tip_xy[t0:], expert_xy[t0:], cfg.score.leave_tol_mm / 1e3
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


def episode_steps(reference: expert.Plan, cfg: EvalConfig) -> int:
    """Control steps of an episode: the expert's nominal plan length x `cfg.episode_factor`,
    capped at `cfg.max_steps`."""
    n_steps = math.ceil(cfg.episode_factor * reference.num_steps)
    return n_steps if cfg.max_steps is None else min(n_steps, cfg.max_steps)


def writing_box(
    canvas_HxW: np.ndarray, paper_xy: tuple[float, float], ink_cfg: ink.InkConfig, cfg: EvalConfig
) -> np.ndarray:
    """The final writing box of an episode: (N, N) uint8, 255 paper, 0 ink, row 0 the
    character's top (`ink.box_image`, as `calligrax.expert` saves it); a diverged canvas's
    non-finite texels count as paper (NaN, -inf) or full ink (+inf)."""
    canvas = np.nan_to_num(canvas_HxW, nan=0.0, posinf=1.0, neginf=0.0)
    return ink.box_image(canvas, cfg.box.center_xy, cfg.box.size, tuple(paper_xy), ink_cfg)


def distinct(canvases_BxHxW: np.ndarray) -> int:
    """How many different canvases there are among B (bit for bit)."""
    return len({np.ascontiguousarray(c).tobytes() for c in canvases_BxHxW})


def episode_perturbations(engine: world_engine.Engine, cfg: EvalConfig) -> perturb.Perturbation:
    """The 2N perturbations of one character: N nominal, then N perturbed."""
    seeds = np.arange(cfg.first_seed, cfg.first_seed + cfg.seeds)
    nominal = engine.perturbations(seeds, 0.0, 0.0)
    perturbed = engine.perturbations(seeds, cfg.lighting_scale, cfg.pose_scale, cfg.factors)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal, perturbed)


def rollout_groups(n: int, batch: int | None) -> list[np.ndarray]:
    """Episode indices per rollout: chunks of `batch`, the last padded with its last index."""
    size = n if batch is None else min(batch, n)
    groups = []
    for start in range(0, n, size):
        idx = np.arange(start, min(start + size, n))
        groups.append(np.concatenate([idx, np.full(size - len(idx), idx[-1])]))
    return groups


def score_character(
    out: Path,
    glyph: glyphs.Glyph,
    reference: expert.Plan,
    n_steps: int,
    tip_BxTx3: np.ndarray,
    canvas_BxHxW: np.ndarray,
    papers: tuple[np.ndarray, np.ndarray, np.ndarray],
    ink_cfg: ink.InkConfig,
    cfg: EvalConfig,
) -> tuple[dict, dict[int, np.ndarray]]:
    """Scores the 2N episodes of one character (N nominal, then N perturbed).

    Writes each final writing box to `out/canvases/<codepoint>/<condition>/<seed>.png`.

    Args:
      papers: (paper_offset_Bx3, paper_xy_Bx2, paper_z_B) of the episodes, world m.

    Returns:
      (the character's report.json entry, the writing-box images by episode index).
    """
    paper_offset_Bx3, paper_xy_Bx2, paper_z_B = papers
    n = cfg.seeds
    seeds = range(cfg.first_seed, cfg.first_seed + n)
    cp = f"{ord(glyph.char):05x}"
    entry: dict[str, Any] = {"codepoint": cp, "strokes": glyph.num_strokes,
                             "episode_steps": n_steps, "expert_steps": reference.num_steps}  # fmt: skip
    boxes = {}
    for ci, cond in enumerate(CONDITIONS):
        episodes = []
        for k, seed in enumerate(seeds):
            b = ci * n + k
            box_img = writing_box(canvas_BxHxW[b], paper_xy_Bx2[b], ink_cfg, cfg)
            boxes[b] = box_img
            rel = f"canvases/{cp}/{cond}/{seed}.png"
            figures.save_png(out / rel, box_img)
            scores = score_episode(
                tip_BxTx3[b], box_img, glyph, reference, float(paper_z_B[b]), cfg
            )
            episodes.append(
                {
                    "seed": seed,
                    "canvas": rel,
                    "paper_offset_mm": [round(1e3 * v, 6) for v in paper_offset_Bx3[b]],
                    **scores,
                }
            )
        score_dicts = [{k: v for k, v in e.items() if k not in EPISODE_INFO} for e in episodes]
        entry[cond] = {"summary": metrics.aggregate(score_dicts), "episodes": episodes}
    for ci, cond in enumerate(CONDITIONS):
        entry[cond]["distinct_canvases"] = distinct(canvas_BxHxW[ci * n : (ci + 1) * n])
    return entry, boxes
