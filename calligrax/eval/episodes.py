"""The perturbations of an evaluation and its characters' report entries (the episodes
themselves: `calligrax.world.episodes`)."""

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
from calligrax.world import episodes as world_episodes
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


def distinct(canvases_BxHxW: np.ndarray) -> int:
    """How many different canvases there are among B (bit for bit)."""
    return len({np.ascontiguousarray(c).tobytes() for c in canvases_BxHxW})


def episode_perturbations(engine: world_engine.Engine, cfg: EvalConfig) -> perturb.Perturbation:
    """The 2N perturbations of one character: N nominal, then N perturbed."""
    seeds = np.arange(cfg.first_seed, cfg.first_seed + cfg.seeds)
    nominal = engine.perturbations(seeds, 0.0, 0.0)
    perturbed = engine.perturbations(seeds, cfg.lighting_scale, cfg.pose_scale, cfg.factors)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), nominal, perturbed)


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
) -> tuple[dict, np.ndarray]:
    """Scores the 2N episodes of one character (N nominal, then N perturbed).

    Writes each final writing box to `out/canvases/<codepoint>/<condition>/<seed>.png`.

    Args:
      papers: (paper_offset_Bx3, paper_xy_Bx2, paper_z_B) of the episodes, world m.

    Returns:
      (the character's report.json entry, the 2N writing boxes, (2N, N, N) uint8).
    """
    paper_offset_Bx3, paper_xy_Bx2, paper_z_B = papers
    n = cfg.seeds
    seeds = range(cfg.first_seed, cfg.first_seed + n)
    cp = f"{ord(glyph.char):05x}"
    entry: dict[str, Any] = {"codepoint": cp, "strokes": glyph.num_strokes,
                             "episode_steps": n_steps, "expert_steps": reference.num_steps}  # fmt: skip
    boxes_BxNxN = np.stack(
        [
            world_episodes.writing_box(canvas_BxHxW[b], cfg.box, paper_xy_Bx2[b], ink_cfg)
            for b in range(len(CONDITIONS) * n)
        ]
    )
    scores_B = world_episodes.score_episodes(
        tip_BxTx3[:, :n_steps], boxes_BxNxN, glyph, reference, paper_z_B, cfg.box, cfg.score
    )
    for ci, cond in enumerate(CONDITIONS):
        episodes = []
        for k, seed in enumerate(seeds):
            b = ci * n + k
            rel = f"canvases/{cp}/{cond}/{seed}.png"
            figures.save_png(out / rel, boxes_BxNxN[b])
            scores = scores_B[b]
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
    return entry, boxes_BxNxN
