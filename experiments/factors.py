"""What fails, and why: the perturbed condition one factor at a time, for a policy and the expert.

    python experiments/factors.py --checkpoint runs/<run> [--seeds 64] [--out DIR]
                                  [--factor NAME ...] [--agents policy,expert]

For each factor of `calligrax.world.perturb.FACTORS` (and for all of them together, `all`) it
runs `calligrax.eval` with only that quantity perturbed at scale 1, for the checkpoint's policy
and for the scripted expert's replay (`--expert`), over the same seeds, and tabulates perturbed
completion per character with 95 % Wilson intervals over the episodes. Every evaluation's
folder (report.json, REPORT.md, canvases) is kept under `--out/<agent>/<factor>/`; the table is
`--out/FACTORS.md`, the numbers `--out/factors.json`. The nominal row is each agent's nominal
condition (the same in every evaluation: it is run again each time).
"""

from __future__ import annotations

import sys
from pathlib import Path

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import cli, io
from calligrax.errors import ConfigError
from calligrax.eval import agents
from calligrax.eval import run as eval_run
from calligrax.eval.config import DEFAULT_CHARACTERS, EvalConfig
from calligrax.task import metrics
from calligrax.train import checkpoint
from calligrax.world import engine as world_engine
from calligrax.world import perturb, scene


def completion(entries: list[dict]) -> dict:
    """Completed / total with the 95 % Wilson interval over `entries` (episode dicts)."""
    k = sum(bool(e["completion"]) for e in entries)
    lo, hi = metrics.wilson_interval(k, len(entries))
    return {"complete": k, "n": len(entries), "rate": k / max(1, len(entries)), "ci95": [lo, hi]}


def table(results: dict, chars: str) -> str:
    """FACTORS.md: one table per agent, a row per factor, completion per character and overall."""
    lines = ["# Perturbed completion, one factor at a time", ""]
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


def main(argv: list[str] | None = None) -> int:
    parser = cli.ArgumentParser(prog="experiments/factors.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="run folder or ckpt_* (needed for the policy)")
    parser.add_argument("--seeds", type=int, default=64)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--factor", action="append", default=[], help="default: every factor")
    parser.add_argument("--agents", default="policy,expert", help="comma-separated: policy,expert")
    parser.add_argument("--characters", help="default: the checkpoint's (the expert: 一人あ永書)")
    parser.add_argument("--out", default=None, help="default runs/factors-<timestamp>")
    parser.add_argument("--max-steps", type=int, help="cap on the episode length (smoke runs)")
    args = parser.parse_args(argv)

    names = [a for a in args.agents.split(",") if a]
    if not names or any(a not in ("policy", "expert") for a in names):
        raise ConfigError(f"--agents {args.agents!r}: give policy, expert or both, comma-separated")
    if "policy" in names and not args.checkpoint:
        raise ConfigError("--checkpoint is needed for the policy (or pass --agents expert)")
    factors = tuple(args.factor) or perturb.FACTORS
    perturb.check_factors(factors)
    out = Path(args.out or io.RUNS_DIR / f"factors-{io.timestamp()}")
    io.check_output_dir(out, "--out", "factors", "choose a new folder")

    engine = world_engine.Engine(
        scene.load_model(), world_engine.RolloutConfig(record_images=False)
    )
    built: dict[str, agents.Agent] = {}
    chars = args.characters
    if "policy" in names:
        ckpt = checkpoint.load_checkpoint(args.checkpoint)
        chars = eval_run.check_compatible(ckpt.config, engine.cfg.render, chars, ckpt.path)
        built["policy"] = agents.policy_agent(
            ckpt.params, ckpt.config.model, ckpt.norm, engine.cfg.control_hz, chars
        )
    chars = chars or DEFAULT_CHARACTERS
    if "expert" in names:
        built["expert"] = agents.expert_agent(engine.model)

    results: dict[str, dict] = {name: {} for name in names}
    for factor in (*factors, "all"):
        for name in names:
            cfg = EvalConfig(
                seeds=args.seeds,
                first_seed=args.first_seed,
                factors=perturb.FACTORS if factor == "all" else (factor,),
                max_steps=args.max_steps,
                video=False,
            )
            print(f"{name}: {factor}", file=sys.stderr)
            rep = eval_run.evaluate(engine, built[name], chars, cfg, out / name / factor).report
            rows = results[name]
            if "nominal" not in rows:
                rows["nominal"] = _row(rep, chars, "nominal")
            rows[factor] = _row(rep, chars, "perturbed")
        # Rewritten after every factor, so an interrupted run keeps what it measured.
        io.write_json(out / "factors.json", {"seeds": args.seeds, "first_seed": args.first_seed,
                                             "characters": chars, "results": results})  # fmt: skip
        io.write_text_atomic(out / "FACTORS.md", table(results, chars))
    print(table(results, chars))
    print(f"wrote {out / 'FACTORS.md'}")
    return 0


def _row(report: dict, chars: str, cond: str) -> dict:
    per = report["per_character"]
    row = {c: completion(per[c][cond]["episodes"]) for c in chars}
    row["total"] = completion([e for c in chars for e in per[c][cond]["episodes"]])
    return row


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
