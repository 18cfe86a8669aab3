"""What a policy does step by step on one character: its stroke clock, presses, height and
distance to the stroke it is due to write.

    python experiments/stroke_trace.py CHECKPOINT CHAR [--seeds 8] [--first-seed 0]
                                       [--out runs/trace]

Rolls the checkpoint's policy out on CHAR for `--seeds` nominal and as many perturbed seeds
from `--first-seed` on (`calligrax.eval`'s episodes, its rules) and records, per control
step, the planner's stroke clock (which stroke is due), its press decision, its progress
along the stroke (KanjiVG units), the tip's height over the sheet and, while the pen is up,
the tip's distance to the due stroke's start (on the seed's moved sheet; the paper offsets are saved beside). Writes `<out>/trace_<codepoint>.npz`
(the series, B x T), `<out>/trace_<codepoint>.png` (height, distance and the clock against
the step, one line per episode) and `<out>/TRACE.md`: per episode,
the strokes the clock reached, the pressed steps and, where the clock stops before the last
stroke, the stall (where the tip stays, how high, how far from the due stroke's start).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import io
from calligrax.errors import CalligraxError
from calligrax.eval import agents, checkpoints
from calligrax.eval.config import EvalConfig
from calligrax.eval.episodes import episode_perturbations
from calligrax.task import glyphs
from calligrax.viz import figures, plots
from calligrax.world import engine as world_engine
from calligrax.world import episodes, scene


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Traced:
    """The policy planner's state with what the engine records each step (`Rollout.trace`)."""

    inner: Any
    trace: Any


def clock_trace(state) -> dict:
    return {"down": state.pen_down, "stroke": state.clock.index, "progress": state.progress}


def trace(ckpt_path: str, char: str, seeds: int, first_seed: int = 0) -> dict:
    """The rollout's series for 2 x `seeds` episodes (nominal, then perturbed, from evaluation
    seed `first_seed`), B x T each."""
    ckpt, _, rollout_cfg = checkpoints.load_policy(ckpt_path, char)
    eng = world_engine.Engine(scene.load_model(), rollout_cfg)
    agent = agents.policy_agent(
        ckpt.policy_params,
        ckpt.config.model,
        ckpt.norm,
        eng.cfg.control_hz,
        char,
        ckpt.config.rules,
    )

    def planner(state: Traced, obs):
        target, inner = agent.planner(state.inner, obs)
        return target, Traced(inner, clock_trace(inner))

    cfg = EvalConfig(seeds=seeds, first_seed=first_seed)
    pert = episode_perturbations(eng, cfg)
    offset_Bx3, _, paper_z_B = eng.paper_places(pert)
    glyph = glyphs.load_glyph(char)
    reference = episodes.reference_plan(eng.model, glyph, cfg.box)
    n_steps = episodes.episode_steps(reference, cfg.episode_factor)
    inner = agent.initial_state([char] * 2 * seeds)
    out = eng.rollout(planner, Traced(inner, clock_trace(inner)), pert, n_steps, progress=True)
    starts_Sx2 = cfg.box.to_world(np.stack([s.points_Nx2[0] for s in glyph.strokes]))
    stroke_BxT = np.asarray(out.trace["stroke"])
    due_BxTx2 = starts_Sx2[np.minimum(stroke_BxT, len(starts_Sx2) - 1)] + offset_Bx3[:, None, :2]
    tip_BxTx3 = out.pose_BxTx7[..., :3]
    return {
        "stroke_BxT": stroke_BxT,
        "down_BxT": np.asarray(out.trace["down"]),
        "progress_BxT": np.asarray(out.trace["progress"]),
        "paper_offset_Bx3": np.asarray(offset_Bx3),
        "height_mm_BxT": 1e3 * (tip_BxTx3[..., 2] - paper_z_B[:, None]),
        "to_start_mm_BxT": 1e3 * np.linalg.norm(tip_BxTx3[..., :2] - due_BxTx2, axis=-1),
        "tip_BxTx3": tip_BxTx3,
        "strokes": np.int32(len(glyph.strokes)),
    }


def stall(series: dict, b: int, tail: int = 40) -> dict | None:
    """Episode b's stall, if its clock ends before the last stroke: where the tip rests over its
    last `tail` steps."""
    if series["stroke_BxT"][b, -1] >= series["strokes"]:
        return None
    xy = series["tip_BxTx3"][b, -tail:, :2]
    return {
        "due_stroke": int(series["stroke_BxT"][b, -1]) + 1,
        "moved_mm": float(1e3 * np.linalg.norm(xy[-1] - xy[0])),
        "height_mm": float(np.median(series["height_mm_BxT"][b, -tail:])),
        "to_start_mm": float(np.median(series["to_start_mm_BxT"][b, -tail:])),
    }


def markdown(char: str, ckpt: str, series: dict, seeds: int, first_seed: int = 0) -> str:
    lines = [
        f"# {char}: {ckpt}",
        "",
        "| episode | strokes reached | pressed steps | stall: due stroke | moved (mm) | height (mm) "
        "| to its start (mm) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for b in range(2 * seeds):
        name = f"{'nominal' if b < seeds else 'perturbed'} {first_seed + b % seeds}"
        reached = min(int(series["stroke_BxT"][b, -1]), int(series["strokes"]))
        s = stall(series, b)
        cells = (
            f"{s['due_stroke']} | {s['moved_mm']:.1f} | {s['height_mm']:.1f} | {s['to_start_mm']:.1f}"
            if s
            else "- | - | - | -"
        )
        lines.append(
            f"| {name} | {reached}/{series['strokes']} | {int(series['down_BxT'][b].sum())} | {cells} |"
        )
    return "\n".join(lines) + "\n"


HEIGHT_CUT_MM = 30.0  # the height panel's top: the first approach comes from 30 cm


def figure(series: dict, title: str) -> np.ndarray:
    steps = np.arange(series["stroke_BxT"].shape[1], dtype=np.float64)
    b = series["stroke_BxT"].shape[0]
    up = ~series["down_BxT"].astype(bool)
    panels = [
        plots.Panel(
            f"{title}: tip height over the sheet (mm, cut at {HEIGHT_CUT_MM:.0f})",
            tuple(
                plots.Series(
                    f"ep {i}", steps, np.minimum(series["height_mm_BxT"][i], HEIGHT_CUT_MM)
                )
                for i in range(b)
            ),
            log_y=False,
        ),
        plots.Panel(
            "pen up: distance to the due stroke's start (mm)",
            tuple(
                plots.Series(
                    f"ep {i}", steps, np.where(up[i], series["to_start_mm_BxT"][i], np.nan)
                )
                for i in range(b)
            ),
            log_y=False,
        ),
        plots.Panel(
            f"the stroke clock: due stroke ({series['strokes'] + 1}: done)",
            tuple(plots.Series(f"ep {i}", steps, series["stroke_BxT"][i] + 1.0) for i in range(b)),
            log_y=False,
        ),
    ]
    return plots.render(panels)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("char")
    parser.add_argument("--seeds", type=int, default=8, help="nominal and perturbed seeds each")
    parser.add_argument("--first-seed", type=int, default=0, help="the first evaluation seed")
    parser.add_argument("--out", type=Path, default=Path("runs/trace"))
    args = parser.parse_args()
    try:
        if args.seeds < 1:
            raise CalligraxError(f"--seeds={args.seeds}: must be >= 1")
        if args.first_seed < 0:
            raise CalligraxError(f"--first-seed={args.first_seed}: must be >= 0")
        series = trace(args.checkpoint, args.char, args.seeds, args.first_seed)
    except CalligraxError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    code = f"{ord(args.char):05x}"
    args.out.mkdir(parents=True, exist_ok=True)
    np.savez(args.out / f"trace_{code}.npz", **series)
    figures.save_png(args.out / f"trace_{code}.png", figure(series, f"U+{code.upper()}"))
    text = markdown(args.char, args.checkpoint, series, args.seeds, args.first_seed)
    io.write_text_atomic(args.out / "TRACE.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
