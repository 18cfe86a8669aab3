"""`python -m calligrax.eval`: closed-loop evaluation of a checkpoint, or of the expert.

    python -m calligrax.eval [--checkpoint RUN_OR_CKPT] [--characters 一人] [--seeds 64]
                             [--first-seed 0] [--lighting-scale 1.0] [--pose-scale 1.0]
                             [--factor NAME ...]
                             [--batch N] [--out DIR] [--no-video] [--expert]
                             [--rules none] [--rules FIELD=VALUE ...] [--ik graph|mink]

Runs `calligrax.eval.run.evaluate_checkpoint` (or `evaluate` of the expert's replay with
`--expert`) and prints each condition's completion and DTW and the report's path.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from calligrax import cli, devices, io
from calligrax.errors import ConfigError
from calligrax.eval.agents import expert_agent
from calligrax.eval.checkpoints import latest_run
from calligrax.eval.config import CONDITIONS, DEFAULT_CHARACTERS, EvalConfig
from calligrax.eval.run import evaluate, evaluate_checkpoint, prepare_out_dir
from calligrax.policy.rules import PlannerRules
from calligrax.world import engine as world_engine
from calligrax.world import ik as world_ik
from calligrax.world import perturb, scene


def main(argv: Sequence[str] | None = None) -> int:
    """Closed-loop evaluation of a trained policy across perturbation seeds."""
    parser = cli.ArgumentParser(prog="calligrax eval", description=main.__doc__)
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
    parser.add_argument("--seeds", type=int, default=EvalConfig.seeds, help="seeds per character")
    parser.add_argument("--first-seed", type=int, default=EvalConfig.first_seed)
    parser.add_argument("--lighting-scale", type=float, default=EvalConfig.lighting_scale)
    parser.add_argument("--pose-scale", type=float, default=EvalConfig.pose_scale)
    parser.add_argument(
        "--factor",
        action="append",
        default=[],
        metavar="NAME",
        help="perturb only this quantity in the perturbed condition (repeatable; default all): "
        + ", ".join(perturb.FACTORS),
    )
    parser.add_argument(
        "--batch",
        type=int,
        help="most episodes per rollout (default: all on a GPU, up to 4096; 128 on the CPU)",
    )
    parser.add_argument(
        "--max-steps", type=int, help="cap on the episode length in control steps (smoke runs)"
    )
    parser.add_argument("--out", help="report folder (default <run_dir>/eval-<timestamp>)")
    parser.add_argument(
        "--rules",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a planner rule of the checkpoint's config (its rules section, "
        "PlannerRules), e.g. --rules max_turn_deg=5 or press_step=none; `--rules none` "
        "switches every rule off (the learned policy alone), `--rules default` the defaults",
    )
    parser.add_argument(
        "--ik",
        choices=world_ik.BACKENDS,
        default="graph",
        help="IK in the jitted rollout (graph, default) or mink on the host (the reference)",
    )
    parser.add_argument("--no-video", action="store_true", help="skip rollouts.mp4")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    devices.initialize()
    devices.check_shared_folder(bool(args.out), "--out DIR")

    cfg = EvalConfig(
        seeds=args.seeds,
        first_seed=args.first_seed,
        lighting_scale=args.lighting_scale,
        pose_scale=args.pose_scale,
        factors=tuple(args.factor) or perturb.FACTORS,
        batch=args.batch,
        max_steps=args.max_steps,
        video=not args.no_video,
    )
    progress = not args.no_progress
    PlannerRules().with_overrides(args.rules)  # a bad --rules fails before any loading
    if args.expert:
        if args.checkpoint:
            raise ConfigError("--expert evaluates the scripted expert: drop --checkpoint")
        if args.rules:
            raise ConfigError(
                "--rules are the learned policy's planner rules: drop them with --expert"
            )
        out = Path(args.out or io.RUNS_DIR / f"eval-expert-{io.timestamp()}")
        if devices.is_main():
            prepare_out_dir(out)
        engine = world_engine.Engine(
            scene.load_model(),
            world_engine.RolloutConfig(record_images=False, ik_backend=args.ik),
        )
        chars = args.characters or DEFAULT_CHARACTERS
        result = evaluate(
            engine, expert_agent(engine.model, cfg.box, chars), chars, cfg, out, {}, None, progress
        )
    else:
        path = args.checkpoint or latest_run(io.RUNS_DIR)
        result = evaluate_checkpoint(
            path, cfg, args.characters, args.out, progress=progress, rules=args.rules, ik=args.ik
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
