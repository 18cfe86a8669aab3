"""What fails, and why: the perturbed condition one factor at a time, for a policy and the expert.

    python experiments/factors.py [--checkpoint RUN] [--agents policy,expert] [--seeds 16]
                                  [--factor NAME ...] [--characters 一人あ永書] [--out DIR]

For every factor of `calligrax.world.perturb.FACTORS` it perturbs only that quantity (scale 1,
the documented distribution; the others nominal) over seeds first_seed .. first_seed + N - 1,
and also runs the nominal condition and every factor together (`all`, the evaluation's
`perturbed` condition). All of one character's episodes (N x (factors + 2)) run as one batched
rollout of the engine, with the episode length and the writing-box scoring of
`calligrax.eval` (`metrics.score_canvas`: completion needs every stroke covered and stray ink
at most 0.1). The table, `--out/FACTORS.md`, gives completion per factor and character with
95 % Wilson intervals over the episodes; `--out/factors.json` every episode's completion,
strokes covered, stray ink and sheet offset. Agents: the checkpoint's policy (`policy`) and
the scripted expert's replay (`expert`, as `calligrax.eval --expert`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli, io
from calligrax.errors import ConfigError
from calligrax.eval import agents, checkpoints
from calligrax.eval.config import DEFAULT_CHARACTERS, EvalConfig
from calligrax.task import glyphs, metrics
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import episodes as world_episodes
from calligrax.world import ink, perturb, scene


def completion(flags: list[bool]) -> dict:
    """Completed / total with the 95 % Wilson interval."""
    k, n = int(sum(flags)), len(flags)
    lo, hi = metrics.wilson_interval(k, n)
    return {"complete": k, "n": n, "rate": k / max(1, n), "ci95": [lo, hi]}


def table(results: dict, chars: str, seeds: int) -> str:
    """FACTORS.md: one table per agent, a row per factor, completion per character and overall."""
    lines = [
        "# Completion, one perturbation factor at a time",
        "",
        f"{seeds} seeds per factor and character; 95 % Wilson intervals over the episodes.",
        "",
    ]
    for agent, rows in results.items():
        lines += [f"## {agent}", "", "| factor | " + " | ".join(chars) + " | all [95 % CI] |"]
        lines.append("| --- |" + " ---: |" * (len(chars) + 1))
        for factor, row in rows.items():
            cells = [f"{row[c]['complete']}/{row[c]['n']}" for c in chars]
            tot = row["total"]
            lo, hi = tot["ci95"]
            cells.append(f"{tot['complete']}/{tot['n']} [{lo:.2f}, {hi:.2f}]")
            lines.append(f"| {factor} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def run_agent(engine, agent, chars, factors, cfg: EvalConfig, progress=True) -> tuple[dict, dict]:
    """(rows of completion per factor, episodes per factor and character) for one agent."""
    seeds = np.arange(cfg.first_seed, cfg.first_seed + cfg.seeds)
    names = ["nominal", *factors, "all"]
    parts = [engine.perturbations(seeds, 0.0, 0.0)]
    parts += [engine.perturbations(seeds, 1.0, 1.0, (f,)) for f in factors]
    parts.append(engine.perturbations(seeds, 1.0, 1.0))
    pert = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    offset_Bx3 = np.asarray(pert.paper_offset_3, np.float64)
    paper_xy_Bx2 = np.asarray(engine.model.body_pos[engine.ids.paper_body][:2]) + offset_Bx3[:, :2]
    n = len(seeds)
    episodes: dict[str, dict[str, list]] = {f: {} for f in names}
    for char in chars:
        glyph = glyphs.load_glyph(char)
        reference = world_episodes.reference_plan(engine.model, glyph, cfg.box)
        n_steps = math.ceil(cfg.episode_factor * reference.num_steps)
        if cfg.max_steps is not None:
            n_steps = min(n_steps, cfg.max_steps)
        print(f"{agent.name} {char}: {len(names) * n} episodes of {n_steps} steps", file=sys.stderr)
        state = agent.initial_state([char] * (len(names) * n))
        result = engine.rollout(agent.planner, state, pert, n_steps, progress=progress)
        for fi, name in enumerate(names):
            rows = []
            for k in range(n):
                b = fi * n + k
                canvas = np.nan_to_num(result.canvas_BxHxW[b], nan=0.0, posinf=1.0, neginf=0.0)
                box = ink.box_image(
                    canvas, cfg.box.center_xy, cfg.box.size, tuple(paper_xy_Bx2[b]), engine.cfg.ink
                )
                s = metrics.score_canvas(box, glyph, cfg.box.size, cfg.score)
                rows.append(
                    {
                        "seed": int(seeds[k]),
                        "completion": bool(s["completion"]),
                        "strokes_covered": int(s["strokes_covered"]),
                        "stray_fraction": float(s["stray_fraction"]),
                        "sheet_offset_mm": [round(1e3 * v, 4) for v in offset_Bx3[b]],
                    }
                )
            episodes[name][char] = rows
    table_rows = {}
    for name in names:
        row = {c: completion([e["completion"] for e in episodes[name][c]]) for c in chars}
        row["total"] = completion([e["completion"] for c in chars for e in episodes[name][c]])
        table_rows[name] = row
    return table_rows, episodes


def main(argv: list[str] | None = None) -> int:
    parser = cli.ArgumentParser(prog="experiments/factors.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="run folder or ckpt_* (needed for the policy)")
    parser.add_argument("--agents", default="policy,expert", help="comma-separated: policy,expert")
    parser.add_argument("--seeds", type=int, default=16, help="seeds per factor and character")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--factor", action="append", default=[], help="default: every factor")
    parser.add_argument("--characters", help="default: the checkpoint's (the expert: 一人あ永書)")
    parser.add_argument("--max-steps", type=int, help="cap on the episode length (smoke runs)")
    parser.add_argument("--out", default=None, help="default runs/factors-<timestamp>")
    args = parser.parse_args(argv)

    names = [a for a in args.agents.split(",") if a]
    if not names or any(a not in ("policy", "expert") for a in names):
        raise ConfigError(f"--agents {args.agents!r}: give policy, expert or both, comma-separated")
    if "policy" in names and not args.checkpoint:
        raise ConfigError("--checkpoint is needed for the policy (or pass --agents expert)")
    factors = tuple(args.factor) or perturb.FACTORS
    perturb.check_factors(factors)
    cfg = EvalConfig(seeds=args.seeds, first_seed=args.first_seed, max_steps=args.max_steps)
    out = io.check_output_dir(
        args.out or io.RUNS_DIR / f"factors-{io.timestamp()}",
        "--out",
        "factors",
        "choose a new folder",
    )

    engine = world_engine.Engine(scene.load_model(), checkpoints.default_rollout())
    built: dict[str, agents.Agent] = {}
    chars = args.characters
    if "policy" in names:
        ckpt = checkpoint.load_checkpoint(args.checkpoint)
        chars = checkpoints.check_compatible(ckpt.config, engine.cfg.render, chars, ckpt.path)
        built["policy"] = agents.policy_agent(
            ckpt.policy_params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, chars
        )
    chars = chars or DEFAULT_CHARACTERS
    if "expert" in names:
        built["expert"] = agents.expert_agent(engine.model)

    results, episodes = {}, {}
    for name in names:
        results[name], episodes[name] = run_agent(engine, built[name], chars, factors, cfg)
        # Written after every agent, so an interrupted run keeps what it measured.
        report = {"seeds": args.seeds, "first_seed": args.first_seed, "characters": chars,
                  "checkpoint": args.checkpoint, "results": results, "episodes": episodes}  # fmt: skip
        io.write_json(Path(out) / "factors.json", report)
        io.write_text_atomic(Path(out) / "FACTORS.md", table(results, chars, args.seeds))
    print(table(results, chars, args.seeds))
    print(f"wrote {Path(out) / 'FACTORS.md'}")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
