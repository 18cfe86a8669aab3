"""`python -m calligrax.eval`: closed-loop evaluation of a checkpoint, or of the expert.

    python -m calligrax.eval [--checkpoint RUN_OR_CKPT] [--characters 一人] [--expert]
                             [--out DIR] [--ik graph|mink] [--no-progress]
                             [--set FIELD=VALUE ...] [FIELD=VALUE ...]

`FIELD=VALUE` (or `--set`) sets any `EvalConfig` field, parsed as every config is
(`calligrax.config`): `seeds=64`, `first_seed=0`, `factors=light_direction,sheet_xy`,
`batch=128`, `max_steps=40`, `video=false`, `score.max_stray=0.2`, `box.size=0.08`; and
`rules.FIELD=VALUE` the checkpoint's planner rules (`PlannerRules`: `rules.press_step=none`,
`rules.max_turn_deg=5`), or `rules=none` (every rule off) and `rules=default`. The older flags
are shorthands for those overrides, applied first:

    --seeds N            seeds=N            --first-seed N      first_seed=N
    --lighting-scale X   lighting_scale=X   --pose-scale X      pose_scale=X
    --factor A --factor B  factors=A,B      --batch N           batch=N
    --max-steps N        max_steps=N        --no-video          video=false
    --rules FIELD=VALUE  rules.FIELD=VALUE  --rules none|default  rules=none|default

Runs `calligrax.eval.run.evaluate_checkpoint` (or `evaluate` of the expert's replay with
`--expert`, which has no rules to set) and prints each condition's completion and DTW and the
report's path.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from calligrax import cli, config, devices, io
from calligrax.errors import ConfigError
from calligrax.eval.agents import expert_agent
from calligrax.eval.checkpoints import default_rollout, eval_config, latest_run
from calligrax.eval.config import CONDITIONS, DEFAULT_CHARACTERS, EvalConfig
from calligrax.eval.run import evaluate, evaluate_checkpoint, prepare_out_dir
from calligrax.world import engine as world_engine
from calligrax.world import ik as world_ik
from calligrax.world import perturb, scene


def build_parser() -> cli.ArgumentParser:
    """The command line of `main`."""
    parser = cli.ArgumentParser(
        prog="calligrax eval",
        description=main.__doc__,
        epilog="FIELD=VALUE sets any EvalConfig field (seeds=64, factors=A,B, video=false, "
        "score.FIELD=..., box.FIELD=...) or, over the checkpoint's, a planner rule "
        "(rules.FIELD=VALUE, rules=none, rules=default); each shorthand flag is one of those.",
    )
    parser.add_argument(
        "--checkpoint",
        help="run folder (its chosen checkpoint, else its newest), <run>/latest, <run>/best or "
        "ckpt_* (default: latest run in runs/)",
    )
    parser.add_argument(
        "--expert", action="store_true", help="evaluate the scripted expert's open-loop replay"
    )
    parser.add_argument(
        "--characters",
        help="characters to evaluate, any KanjiVG covers (default: the checkpoint's own; the "
        "report marks each trained or unseen)",
    )
    shorthand = parser.add_argument_group("shorthands for FIELD=VALUE overrides")
    shorthand.add_argument(
        "--seeds", metavar="N", help=f"seeds=N: seeds per character ({EvalConfig.seeds})"
    )
    shorthand.add_argument(
        "--first-seed", metavar="N", help=f"first_seed=N ({EvalConfig.first_seed})"
    )
    shorthand.add_argument(
        "--lighting-scale", metavar="X", help=f"lighting_scale=X ({EvalConfig.lighting_scale:g})"
    )
    shorthand.add_argument(
        "--pose-scale", metavar="X", help=f"pose_scale=X ({EvalConfig.pose_scale:g})"
    )
    shorthand.add_argument(
        "--factor",
        action="append",
        default=[],
        metavar="NAME",
        help="factors=NAME,...: perturb only this quantity in the perturbed condition "
        "(repeatable; default all): " + ", ".join(perturb.FACTORS),
    )
    shorthand.add_argument(
        "--batch",
        metavar="N",
        help="batch=N: most episodes per rollout (default: all on a GPU, up to 4096; 128 on "
        "the CPU)",
    )
    shorthand.add_argument(
        "--max-steps", metavar="N", help="max_steps=N: cap on the episode length (smoke runs)"
    )
    shorthand.add_argument("--no-video", action="store_true", help="video=false: no rollouts.mp4")
    cli.add_rules(shorthand)
    parser.add_argument("--out", help="report folder (default <run_dir>/eval-<timestamp>)")
    parser.add_argument(
        "--ik",
        choices=world_ik.BACKENDS,
        default="graph",
        help="IK in the jitted rollout (graph, default) or mink on the host (the reference)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    cli.add_overrides(
        parser,
        "set an EvalConfig field, e.g. --set seeds=8 or rules.press=false (repeatable)",
    )
    return parser


def overrides(args: argparse.Namespace) -> list[str]:
    """The command line's `FIELD=VALUE` overrides: the shorthand flags', then `--set`'s and the
    positional ones, in order."""
    flags = {
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "lighting_scale": args.lighting_scale,
        "pose_scale": args.pose_scale,
        "factors": ",".join(args.factor) or None,
        "batch": args.batch,
        "max_steps": args.max_steps,
        "video": "false" if args.no_video else None,
    }
    sets = [f"{name}={value}" for name, value in flags.items() if value is not None]
    sets += cli.rules_overrides(args.rules)
    return [*sets, *args.set, *args.overrides]


def main(argv: Sequence[str] | None = None) -> int:
    """Closed-loop evaluation of a trained policy across perturbation seeds."""
    args = build_parser().parse_intermixed_args(argv)  # FIELD=VALUE before and after flags
    devices.initialize()
    devices.check_shared_folder(bool(args.out), "--out DIR")

    sets = overrides(args)
    cfg = eval_config(sets)  # a bad field or value fails before any loading
    progress = not args.no_progress
    if args.expert:
        if args.checkpoint:
            raise ConfigError("--expert evaluates the scripted expert: drop --checkpoint")
        if "rules" in config.overridden(sets):
            raise ConfigError(
                "rules.* (--rules) are the learned policy's planner rules: drop them with --expert"
            )
        out = Path(args.out or io.RUNS_DIR / f"eval-expert-{io.timestamp()}")
        if devices.is_main():
            prepare_out_dir(out)
        engine = world_engine.Engine(scene.load_model(), default_rollout(args.ik))
        chars = args.characters or DEFAULT_CHARACTERS
        result = evaluate(
            engine, expert_agent(engine.model, cfg.box, chars), chars, cfg, out, {}, None, progress
        )
    else:
        path = args.checkpoint or latest_run(io.RUNS_DIR)
        cfg = eval_config(sets, path)  # rules.* over the checkpoint's own
        result = evaluate_checkpoint(
            path, cfg, args.characters, args.out, progress=progress, ik=args.ik
        )
    if not devices.is_main():
        return 0  # process 0 reports
    groups = result.report.get("summary_by_training", {})
    shown = [("", result.report["summary"])]
    if len(groups) > 1:
        shown += [(f"{mark} {g['characters']}, ", g) for mark, g in groups.items()]
    for label, summary in shown:
        for cond in CONDITIONS:
            s = summary[cond]
            lo, hi = s["completion_ci95"]
            dtw = s.get("dtw_mm_mean")
            print(
                f"{label}{cond}: completion {s['completion_rate']:.2f} [{lo:.2f}, {hi:.2f}] over "
                f"{s['n']} episodes, DTW {'n/a' if dtw is None else f'{dtw:.2f} mm'}"
            )
    print(f"report: {result.out_dir / 'REPORT.md'} ({result.timing['total_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
